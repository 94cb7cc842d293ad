"""Session 16's cheaper simulation loop: every fast path gives the numbers of the code it replaced, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist._numba import HAVE_NUMBA
from teleassist.errors import InputError
from teleassist.robot import qpid
from teleassist.sim import ControlOutput, World, run

# the compiled kernels' own tests (TELEASSIST_NUMBA=0 or no numba: the numpy paths only, tested elsewhere)
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba off (teleassist._numba): no compiled kernel to compare")


def test_ok_result_is_the_dataclass_the_constructor_builds():
    tau, qdd, commanded, timings = np.arange(3.0), np.ones(3), {"right": np.zeros(3)}, {"total": 1e-4}
    fast = qpid._ok_result(tau, qdd, 0.25, 0.5, commanded, timings)
    slow = qpid.StepResult(tau, qdd, "ok", "", 0.25, 0.25, 0.5, commanded, timings)
    assert type(fast) is qpid.StepResult
    assert list(vars(fast)) == list(vars(slow))  # the same fields in the same order (repr, asdict)
    for key, value in vars(slow).items():  # the very objects, or equal scalars and strings
        assert vars(fast)[key] is value or (not isinstance(value, (np.ndarray, dict)) and vars(fast)[key] == value), key
    assert repr(fast) == repr(slow)


def test_check_state_still_converts_and_rejects(talos):
    layer = qpid.QPInverseDynamics(talos)
    q, v = layer._check_state(list(talos.q_default), np.zeros(talos.nv, dtype=np.float32))
    assert q.dtype == np.float64 and v.dtype == np.float64
    q2, _ = layer._check_state(talos.q_default.astype(">f8"), np.zeros(talos.nv))  # non-native byte order
    assert q2.dtype.isnative and np.array_equal(q2, talos.q_default)
    with pytest.raises(InputError, match="non-finite"):
        layer._check_state(talos.q_default, np.full(talos.nv, np.nan))
    with pytest.raises(InputError, match="shape"):
        layer._check_state(talos.q_default[:-1], np.zeros(talos.nv))


def test_clip_as_minimum_of_maximum_gives_np_clip_bits():
    """WholeBodyQP's limit-disturbance sample: max then min with d > 0 is np.clip, NaN and ±0 included."""
    rng = np.random.default_rng(1)
    for d in (1e-3, 1.0, 10.0):
        x = np.concatenate([rng.normal(size=5000) * 20, [np.nan, -0.0, 0.0, d, -d, np.inf, -np.inf]])
        e = x.copy()
        np.maximum(e, -d, out=e)
        np.minimum(e, d, out=e)
        assert e.tobytes() == np.clip(x, -d, d).tobytes()


class _Internals:
    """A controller whose internals are of every kind a controller logs: float64 arrays and scalars,
    Python floats and bools, integer arrays, lists, a non-native float array."""

    def __init__(self, robot):
        self.robot = robot

    def step(self, t, obs, cmd):
        k = int(round(t * 1e3))
        return ControlOutput(np.zeros(self.robot.nv), internals={
            "f64": np.full((2, 3), 0.1 * k), "f64_0d": np.array(k / 7), "py_float": k / 3, "py_bool": k % 2 == 0,
            "ints": np.arange(3) * k, "list": [k, 0.5], "swapped": np.full(2, k / 9, dtype=">f8"), "f32": np.float32(k / 11),
        })


def test_recorder_stores_every_kind_of_internal_as_np_asarray_float_would(talos):
    log = run(World(talos), _Internals(talos), None, 0.02)
    k = np.arange(20)
    expected = {
        "f64": np.full((20, 2, 3), 0.1) * k[:, None, None], "f64_0d": k / 7, "py_float": k / 3,
        "py_bool": (k % 2 == 0).astype(float), "ints": np.arange(3.0)[None] * k[:, None],
        "list": np.stack([k, np.full(20, 0.5)], axis=1), "swapped": np.repeat((k / 9)[:, None], 2, axis=1),
        "f32": np.asarray([np.asarray(np.float32(i / 11), dtype=float) for i in k]),
    }
    for key, want in expected.items():
        got = log[key]
        assert got.dtype == np.float64 and got.tobytes() == np.asarray(want, dtype=float).tobytes(), key
    assert log["grasped"].dtype == bool and not log["grasped"].any()


def test_whole_body_terms_live_views_follow_pinocchio_data():
    """WholeBodyTerms reads data.M, data.nle, data.Jcom through views kept from construction: after
    updates at other states they are still pinocchio's buffers and hold what a fresh read gives."""
    from teleassist.robot import load_robot
    from teleassist.robot.wholebody import WholeBodyTerms, load_feet

    robot = load_robot("talos")
    terms = WholeBodyTerms(robot, tuple(load_feet(robot)))
    rng = np.random.default_rng(2)
    for _ in range(3):
        q = robot.q_default.copy()
        q[7:] += 0.1 * rng.normal(size=robot.nv - 6)
        terms.update(q, rng.normal(size=robot.nv))
        d = terms.data
        for view, fresh in ((terms._data_M, d.M), (terms._data_nle, d.nle), (terms._data_Jcom, d.Jcom)):
            assert np.shares_memory(view, fresh) and view.tobytes() == fresh.tobytes()
        assert terms.Jcom.tobytes() == d.Jcom.tobytes() and terms.h.tobytes() == d.nle.tobytes()


# -- session 17: the world's elementwise arithmetic and the hands' Λ⁻¹ in compiled kernels ------------


def _fused_multiply_adds(dispatcher) -> int:
    """vfmadd/vfmsub/vfnmadd instructions in the machine code of every signature ``dispatcher`` has
    compiled, recompiled from its source with its options (numba cannot show the code of a kernel it
    loaded from its cache); asserts that the code multiplies at all (the check is not vacuous)."""
    import re

    from numba import njit

    assert dispatcher.signatures
    fresh = njit(**{k: v for k, v in dispatcher.targetoptions.items() if k not in ("cache", "nopython")})(dispatcher.py_func)
    for sig in dispatcher.signatures:
        fresh.compile(sig)
    code = "\n".join(fresh.inspect_asm().values())
    assert re.search(r"\bvmul[sp]d\b", code), "no multiplication in the machine code: wrong kernel?"
    return len(re.findall(r"\bv?fn?m(?:add|sub)\w*", code))


@needs_numba
def test_world_kernels_give_the_numpy_numbers_bit_for_bit():
    """sim/_kernels.py against the numpy code World.step ran before (session 16), on random inputs
    over 16 decades, NaN included; and no fused multiply-add in their machine code."""
    import pinocchio as pin

    from teleassist.sim import _kernels as K

    model = pin.buildSampleModelManipulator()  # revolute joints only (nq = nv = 6): integrate is q + dq
    assert all(model.joints[j].shortname() in ("JointModelRX", "JointModelRY", "JointModelRZ") for j in range(1, model.njoints))
    rng = np.random.default_rng(17)
    for _ in range(3000):
        nr = int(rng.integers(1, 40))
        nv = nr + int(rng.integers(0, 3))
        scale = 10.0 ** rng.uniform(-8, 8, size=3)
        tau_r, v = rng.normal(size=nr) * scale[0], rng.normal(size=nv) * scale[1]
        damping, has_damping = np.abs(rng.normal(size=nr)) * scale[2], bool(rng.random() < 0.7)
        valve_v, valve_damping = np.arange(nr, nv, dtype=np.int64), np.abs(rng.normal(size=nv - nr))
        ref = np.zeros(nv)
        ref[:nr] = tau_r
        if has_damping:
            ref[:nr] -= damping * v[:nr]
        for iv, d in zip(valve_v, valve_damping):
            ref[iv] -= d * v[iv]
        out = np.empty(nv)
        K.generalized_forces(tau_r, v, damping, has_damping, valve_v, valve_damping, out)
        assert out.tobytes() == ref.tobytes()

        a, q, dt = rng.normal(size=nv) * scale[2], rng.normal(size=nv), float(10.0 ** rng.uniform(-4, -1))
        if rng.random() < 0.05:
            a[rng.integers(nv)] = np.nan
        stopped = [int(i) for i in valve_v if rng.random() < 0.5]
        stop_q = np.sort(rng.choice(nr, size=min(nr, 7), replace=False)).astype(np.int64)
        lo, hi = q[stop_q] - rng.uniform(0, 1e-2, stop_q.size), q[stop_q] + rng.uniform(0, 1e-2, stop_q.size)
        v_ref = v + dt * a
        if stopped:
            v_ref[stopped] = 0.0
        q_free = q[stop_q] + dt * v_ref[stop_q]
        buf = np.zeros(2, dtype=np.int64)
        buf[: len(stopped)] = stopped
        v_next, dq, q_next = np.empty(nv), np.empty(nv), np.empty(nv)
        finite, finite_q, hits = K.advance_velocity(v, a, dt, buf, len(stopped), q, stop_q, stop_q, lo, hi, v_next, dq, q_next, True)
        q_ref = pin.integrate(model, q, v_ref * dt) if nv == model.nq else q + v_ref * dt  # a vector space: q + dq
        assert v_next.tobytes() == v_ref.tobytes() and dq.tobytes() == (v_ref * dt).tobytes() and q_next.tobytes() == q_ref.tobytes()
        assert finite == bool(np.isfinite(v_ref).all()) and finite_q == bool(np.isfinite(q_ref).all())
        assert hits == bool(((q_free > hi) | (q_free < lo)).any())
    assert _fused_multiply_adds(K.generalized_forces) == 0 and _fused_multiply_adds(K.advance_velocity) == 0


@needs_numba
def test_compiled_world_step_logs_the_numpy_steps_numbers(talos):
    """A closed loop whose valve sticks and slides, with joint damping and an arm driven into its end
    stops: every logged array of the compiled World.step equals the numpy path's, bit for bit."""
    from teleassist.sim import Valve, _kernels
    from teleassist.sim.controllers import GravityCompensation

    assert _kernels.HAVE_NUMBA
    hand = World(talos).observe().hand_pos[1]
    logs = []
    for compiled in (True, False):
        world = World(talos, [Valve.with_handle_at(hand)], joint_damping=0.1)
        world._compiled = compiled
        assert world.grasp("right", "valve")
        base = GravityCompensation(talos, joint_damping=0.5)

        class Push:  # gravity compensation plus a torque that drives the left arm into its stops
            def step(self, t, obs, cmd):
                out = base.step(t, obs, cmd)
                tau = out.tau.copy()
                tau[2:6] += 40.0 * np.sin(7.0 * t)
                return ControlOutput(tau)

        logs.append((run(world, Push(), None, 0.3), dict(world.stop_ticks)))
    (fast, stops), (slow, stops_slow) = logs
    assert stops and stops == stops_slow  # the end stops acted, the same ticks
    assert set(fast.arrays) == set(slow.arrays)
    for key in fast.arrays:
        assert fast[key].tobytes() == slow[key].tobytes(), key


@needs_numba
def test_inverse_lambda_kernel_gives_scipy_lapack_numbers(talos):
    """DynamicsTerms.inverse_lambda through the compiled LAPACK calls equals scipy.linalg.lapack's
    dpotrf + dtrtrs + YᵀY bit for bit (random states, both hands); cholesky() is dpotrf's clean factor."""
    from scipy.linalg.lapack import dpotrf, dtrtrs
    import pinocchio as pin

    terms = qpid.DynamicsTerms(talos)
    assert terms._lapack
    rng = np.random.default_rng(5)
    for _ in range(100):
        terms.update(pin.randomConfiguration(talos.model), rng.normal(size=talos.nv))
        L, _ = dpotrf(terms.M, lower=1, clean=1)
        for i in range(len(talos.hands)):
            Y, _ = dtrtrs(L, terms.J[i, :3].T, lower=1)
            assert terms.inverse_lambda(i).tobytes() == (Y.T @ Y).tobytes()
        assert terms.cholesky().tobytes() == L.tobytes()


@needs_numba
def test_whole_body_elementwise_kernels_give_the_numpy_numbers_bit_for_bit():
    """The torque-rate and limit-disturbance kernels of WholeBodyQP.step against the numpy lines they
    replace (random inputs, NaN, −0 and clipped samples included); no fused multiply-add."""
    from teleassist.robot import _kernels as K

    rng = np.random.default_rng(3)
    for _ in range(500):
        nv, nf = int(rng.integers(1, 40)), int(rng.integers(0, 13))
        n = nv + nf
        BtB, g = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-6, 6), rng.normal(size=n)
        g[rng.random(n) < 0.1] = -0.0
        w, eps = float(10.0 ** rng.uniform(-4, 0)), float(10.0 ** rng.uniform(-8, -4))
        P, c = rng.normal(size=(n, n)), rng.normal(size=n)
        P_ref, c_ref, B_ref = P.copy(), c.copy(), BtB.copy()
        B_ref *= w
        P_ref[:nv, :nv] += B_ref[:nv, :nv]
        P_ref[:nv, nv:] = B_ref[:nv, nv:]
        P_ref[nv:, :nv] = B_ref[nv:, :nv]
        P_ref[nv:, nv:] = B_ref[nv:, nv:]
        P_ref.flat[nv * (n + 1) :: n + 1] += eps
        c_ref[nv:] = 0.0
        c_ref += w * g
        K.wb_torque_rate(BtB, g, w, eps, nv, P, c)
        assert P.tobytes() == P_ref.tobytes() and c.tobytes() == c_ref.tobytes() and BtB.tobytes() == B_ref.tobytes()

        na, dt, d_max = int(rng.integers(1, 40)), 1e-3, float(rng.choice([1e-3, 1.0, 10.0]))
        v_a, v_prev, qdd_prev = rng.normal(size=na), rng.normal(size=na), rng.normal(size=na) * 1e3
        v_a[rng.random(na) < 0.05] = np.nan
        d_hat, bl, bu = rng.normal(size=na), rng.normal(size=na + 6), rng.normal(size=na + 6)
        d_ref, bl_ref, bu_ref = d_hat.copy(), bl.copy(), bu.copy()
        e = (v_a - v_prev) / dt - qdd_prev
        np.maximum(e, -d_max, out=e)
        np.minimum(e, d_max, out=e)
        d_ref += min(1.0, dt / 0.02) * (e - d_ref)
        bl_ref[6:] -= d_ref
        bu_ref[6:] -= d_ref
        K.wb_limit_disturbance(v_a, v_prev, qdd_prev, dt, d_max, min(1.0, dt / 0.02), d_hat, bl, bu, 6)
        assert d_hat.tobytes() == d_ref.tobytes() and bl.tobytes() == bl_ref.tobytes() and bu.tobytes() == bu_ref.tobytes()
    assert _fused_multiply_adds(K.wb_torque_rate) == 0 and _fused_multiply_adds(K.wb_limit_disturbance) == 0


@needs_numba
@pytest.mark.parametrize("impedance, kernel", [("force", "force_impedance"), ("acceleration", "acceleration_impedance")])
def test_compiled_force_law_gives_the_numpy_law_bit_for_bit(talos, monkeypatch, impedance, kernel):
    """commanded_acceleration's linear laws (impedance="force": Λ⁻¹ K e + Λ⁻¹ D ė; "acceleration":
    K e + D ė) through the compiled kernel that calls numpy's own cblas_dgemv/ddot (each call goes
    through it) equal the numpy code bit for bit: random states and targets with and without
    damping, reference velocity, feed-forward, and saturating springs."""
    import pinocchio as pin

    from teleassist.robot import _kernels

    assert _kernels.HAVE_NUMPY_BLAS
    calls, compiled = [], getattr(_kernels, kernel)
    monkeypatch.setattr(_kernels, kernel, lambda *args: calls.append(1) or compiled(*args))
    fast, slow = qpid.QPInverseDynamics(talos), qpid.QPInverseDynamics(talos)
    slow._force_kernel = False
    assert fast._force_kernel
    rng = np.random.default_rng(11)
    for _ in range(300):
        q, v = pin.randomConfiguration(talos.model), rng.normal(size=talos.nv)
        fast.terms.update(q, v)
        slow.terms.update(q, v)
        i = int(rng.integers(len(talos.hands)))
        p = fast.terms.placement[i].translation
        kw = dict(position=p + rng.normal(size=3) * 10.0 ** rng.uniform(-4, 0.5), impedance=impedance,
                  stiffness=rng.choice([1500.0, None]) or np.diag(rng.uniform(10, 3000, 3)))
        if rng.random() < 0.8:
            kw["damping"] = float(rng.uniform(1, 100))
        if rng.random() < 0.5:
            kw["velocity"] = rng.normal(size=3)
        if rng.random() < 0.5:
            kw["acceleration"] = rng.normal(size=3)
        target = qpid.HandTarget(**kw)
        assert fast.commanded_acceleration(i, target).tobytes() == slow.commanded_acceleration(i, target).tobytes()
    assert len(calls) == 300  # the fast layer's every call, the slow one's none


# -- session 19: the operator authority of the arbiter's product in one compiled call ------------------


@needs_numba
def test_compiled_authority_gives_fuses_numbers_bit_for_bit_and_its_errors():
    """AuthorityArbiter.command through control/_sharing_kernel.authority equals fuse's numpy path
    bit for bit (random Σ̂_u off symmetric by an ulp, random Σ_op, D = 3 and 6, ramp weights), and
    refuses a bad Σ̂_u with fuse's errors; the kernel's machine code has no fused multiply-add."""
    from teleassist.control import _sharing_kernel
    from teleassist.control.sharing import AuthorityArbiter, fuse
    from teleassist.errors import NotPositiveDefiniteError

    assert _sharing_kernel.HAVE_KERNEL
    rng = np.random.default_rng(19)
    spd = lambda D, s: (lambda A: A @ A.T + 1e-3 * np.eye(D))(s * rng.normal(size=(D, D)))  # noqa: E731
    for D in (3, 6):
        arbiter = AuthorityArbiter("shared", control_dt=1e-3, ramp_time=0.05)
        for k in range(400):
            Sm = spd(D, 10.0 ** rng.uniform(-3, 3))
            Sm[0, 1] = np.nextafter(Sm[0, 1], np.inf)  # symmetrised, as fuse does
            So = spd(D, 10.0 ** rng.uniform(-3, 3)) if k % 5 == 0 or k == 0 else So
            u_m, u_o = rng.normal(size=D), rng.normal(size=D)
            got = arbiter.command(u_m, Sm, u_o, So)
            want = fuse(u_m, Sm, u_o, So, got.weight)
            assert got.u.tobytes() == want.u.tobytes() and got.authority.tobytes() == want.authority.tobytes()
        assert 0.0 < got.weight <= 1.0
        bad = Sm.copy()
        bad[1, 1] = np.nan
        with pytest.raises(InputError, match="Sigma_model: contains NaN"):
            arbiter.command(u_m, bad, u_o, So)
        bad = Sm.copy()
        bad[0, 1] += 1e-3 * abs(bad[0, 1]) + 1.0
        with pytest.raises(NotPositiveDefiniteError, match="Sigma_model: not symmetric"):
            arbiter.command(u_m, bad, u_o, So)
        with pytest.raises(NotPositiveDefiniteError, match="not positive definite"):
            arbiter.command(u_m, -1e15 * np.eye(D), u_o, So)
        with pytest.raises(InputError, match="Sigma_model \\+ Sigma_op: contains NaN"), np.errstate(over="ignore"):
            arbiter.command(u_m, 1e308 * np.eye(D), u_o, 1e308 * np.eye(D))  # (their symmetrised sum overflows)
    assert _fused_multiply_adds(_sharing_kernel.authority) == 0


@needs_numba
def test_torque_rate_kernels_make_numpys_own_blas_calls_bit_for_bit():
    """The torque-rate terms of QPInverseDynamics.step (P += w M M, c += w M (h − τ⁻)) and of
    WholeBodyQP.step (BᵀB and Bᵀ(h_a − τ⁻) for B the torque rows of A, then the elementwise rest)
    through one compiled call each, which makes the cblas_dgemm/dsyrk/dgemv calls numpy's matmul
    makes into numpy's own OpenBLAS: the numbers of the numpy lines, bit for bit, on random inputs
    over 12 decades (−0 included); no fused multiply-add in their elementwise code."""
    from teleassist.robot import _kernels as K

    assert K.HAVE_NUMPY_BLAS
    rng = np.random.default_rng(19)
    for _ in range(400):
        n = int(rng.integers(1, 50))
        M = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-6, 6)
        if rng.random() < 0.7:  # a mass matrix is symmetric (the same buffer twice, not a transpose: gemm)
            M = M + M.T
        h, tau_prev = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3), rng.normal(size=n)
        tau_prev[rng.random(n) < 0.1] = -0.0
        w = float(10.0 ** rng.uniform(-4, 0))
        P, c = rng.normal(size=(n, n)), rng.normal(size=n)
        P_ref, c_ref, MM, dh, Mdh = P.copy(), c.copy(), np.zeros((n, n)), np.zeros(n), np.zeros(n)
        np.matmul(M, M, out=MM)  # QPInverseDynamics._torque_rate_numpy's lines
        MM *= w
        P_ref += MM
        np.subtract(h, tau_prev, out=dh)
        np.matmul(M, dh, out=Mdh)
        Mdh *= w
        c_ref += Mdh
        bufs = np.zeros((n, n)), np.zeros(n), np.zeros(n)
        K.torque_rate(M, h, tau_prev, w, P, c, *bufs)
        assert P.tobytes() == P_ref.tobytes() and c.tobytes() == c_ref.tobytes()
        assert bufs[0].tobytes() == MM.tobytes() and bufs[2].tobytes() == Mdh.tobytes()

        nv, nc = int(rng.integers(7, 40)), int(rng.integers(0, 3))
        nx, na = nv + 6 * nc, nv - 6
        A = rng.normal(size=(6 + 17 * nc + na, nx)) * 10.0 ** rng.uniform(-6, 6)
        B = A[6 + 17 * nc :]  # WholeBodyQP's view of A's torque rows
        h_a, eps = rng.normal(size=na) * 100.0, float(10.0 ** rng.uniform(-8, -4))
        P, c = rng.normal(size=(nx, nx)), rng.normal(size=nx)
        P_ref, c_ref, BtB = P.copy(), c.copy(), np.empty((nx, nx))
        np.matmul(B.T, B, out=BtB)  # WholeBodyQP.step's numpy lines, then the elementwise kernel
        tp = tau_prev[:na] if n >= na else np.zeros(na)
        g = B.T @ (h_a - tp)
        K.wb_torque_rate(BtB, g, w, eps, nv, P_ref, c_ref)
        BtB_fast, dh_a, g_fast = np.empty((nx, nx)), np.empty(na), np.empty(nx)
        K.wb_torque_rate_terms(B, h_a, tp, w, eps, nv, P, c, BtB_fast, dh_a, g_fast)
        assert P.tobytes() == P_ref.tobytes() and c.tobytes() == c_ref.tobytes()
        assert BtB_fast.tobytes() == BtB.tobytes() and g_fast.tobytes() == g.tobytes()
    assert _fused_multiply_adds(K.torque_rate) == 0 and _fused_multiply_adds(K.wb_torque_rate_terms) == 0


def _foot_violations(feet, friction_margin, lam, rows):
    """StandingWorld._violation of every foot with a row (its only state is the friction margin)."""
    from types import SimpleNamespace

    from teleassist.sim.feet import StandingWorld

    world = SimpleNamespace(friction_margin=friction_margin)
    return [StandingWorld._violation(world, f, lam[r : r + 6]) for f, r in zip(feet, rows) if r >= 0]


@needs_numba
def test_compiled_feet_test_never_keeps_a_foot_the_exact_test_releases():
    """sim/_kernels.feet_within (StandingWorld._solve's compiled test): True only where
    StandingWorld._violation finds nothing for every foot in contact, with the wrenches copied (zeros
    without a contact), on random wrenches inside, on and beyond each bound (friction cone, twist,
    centre of pressure, f_z ≤ 0, NaN); and True for most wrenches well inside (not vacuous)."""
    from teleassist.robot.wholebody import FootContact
    from teleassist.sim import _kernels as K

    rng = np.random.default_rng(23)
    kept = inside = 0
    for trial in range(4000):
        feet = [FootContact(f"f{j}", "sole", lx_front=float(rng.uniform(0.05, 0.2)), lx_back=float(rng.uniform(0.05, 0.2)),
                            ly=float(rng.uniform(0.03, 0.1)), mu=float(rng.uniform(0.1, 1.0)), mu_torsion=float(rng.uniform(0.005, 0.05)))
                for j in range(2)]
        m = float(rng.choice([1.0, 1.0, 1.5, 3.0]))
        rows = np.array([0, 6] if rng.random() < 0.8 else [int(rng.choice([0, -1])), -1 if rng.random() < 0.5 else 6], dtype=np.int64)
        lam = np.empty(12)
        for j, f in enumerate(feet):
            fz = float(rng.uniform(1.0, 800.0))
            scale = rng.choice([0.5, 0.999999, 1.0, 1.000001, 1.5])  # well inside, at and just beyond a bound
            which = int(rng.integers(4))
            mu, mu_z = f.mu / m, f.mu_torsion / m
            angle = rng.uniform(0, 2 * np.pi)
            r_xy = (scale if which == 0 else 0.5) * mu * fz * (1 + 1e-6)
            tz = (scale if which == 1 else 0.5) * mu_z * fz * rng.choice([-1.0, 1.0])
            px = (scale if which == 2 else 0.5) * rng.choice([-f.lx_back, f.lx_front]) / m
            py = (scale if which == 3 else 0.5) * rng.choice([-f.ly, f.ly]) / m
            lam[6 * j : 6 * j + 6] = r_xy * np.cos(angle), r_xy * np.sin(angle), fz, py * fz, -px * fz, tz
            if rng.random() < 0.03:
                lam[6 * j + int(rng.integers(6))] = rng.choice([np.nan, -0.0, 0.0, -5.0])
            inside += bool(scale == 0.5)
        bounds = np.array([[f.mu / m, f.mu_torsion / m, -f.lx_back / m - 1e-9, f.lx_front / m + 1e-9, f.ly / m + 1e-9] for f in feet])
        wrenches = np.full((2, 6), np.nan)
        ok = K.feet_within(lam, rows, bounds, wrenches)
        for j in range(2):
            expected = lam[rows[j] : rows[j] + 6] if rows[j] >= 0 else np.zeros(6)
            assert wrenches[j].tobytes() == expected.tobytes()
        if ok:
            kept += 1
            assert _foot_violations(feet, m, lam, rows) == [""] * int((rows >= 0).sum()), trial
    assert kept > 0.3 * 4000  # most wrenches well inside are decided by the kernel alone
    assert _fused_multiply_adds(K.feet_within) == 0


@needs_numba
def test_standing_world_logs_the_same_with_the_compiled_feet_test(monkeypatch):
    """Standing Talos holding the valve under the whole-body QP, 0.15 s: the compiled feet test of
    StandingWorld._solve and the Python loop it skips (forced by a kernel that never decides) give
    the same log and foot wrenches, bit for bit."""
    from teleassist.robot import load_robot
    from teleassist.robot.wholebody import WholeBodyQP
    from teleassist.sim import Valve, _kernels
    from teleassist.sim.feet import StandingWorld

    robot = load_robot("talos")
    hand = StandingWorld(robot).observe().hand_pos[1]

    class Hold:
        def __init__(self):
            self.qp = WholeBodyQP(robot)

        def step(self, t, obs, cmd):
            target = qpid.HandTarget(position=hand + np.array([0.0, 0.0, 0.02 * t]), stiffness=800.0, damping=60.0)
            return ControlOutput(self.qp.step(obs.q, obs.v, {"right": target}).tau)

    runs, decided, compiled = [], [], _kernels.feet_within
    for decide in (True, False):
        monkeypatch.setattr(_kernels, "feet_within", lambda *args: decided.append(compiled(*args)) or decided[-1] if decide else False)
        world = StandingWorld(robot, [Valve.with_handle_at(hand)], joint_damping=0.1)
        if decide:
            decided.clear()  # the world's warm-up call at construction (World._warm_up_kernels) is not a step
        assert world.grasp("right", "valve")
        log = run(world, Hold(), None, 0.15)
        runs.append((log, world.foot_wrenches, list(world.foot_events)))
    (fast, w_fast, ev_fast), (slow, w_slow, ev_slow) = runs
    assert len(decided) >= 150 and all(decided)  # the compiled test decided every step of the first run
    assert set(fast.arrays) == set(slow.arrays) and ev_fast == ev_slow
    for key in fast.arrays:
        assert fast[key].tobytes() == slow[key].tobytes(), key
    assert list(w_fast) == list(w_slow) and all(w_fast[k].tobytes() == w_slow[k].tobytes() for k in w_fast)


# -- session 19: the tick's plan reading in one compiled call -----------------------------------------


@needs_numba
def test_compiled_plan_command_gives_the_numpy_paths_numbers_bit_for_bit():
    """Assistant.plan_command through assistant/_kernels.plan_command equals its numpy path bit for bit
    (every output, the commanded triple a cross-fade starts from, the moving average's buffers) over
    ticks that read random plans before their start, inside, past their end, at step 0, during the
    run's start fade and during cross-fades of random length (D = 3 and 6); shapes that do not fit
    write nothing and leave the numpy path; the machine code has no fused multiply-add."""
    from types import SimpleNamespace

    from teleassist.assistant import _kernels as tick_kernels
    from teleassist.assistant.tick import Assistant

    class Reader:  # the plan-reading state of an Assistant, nothing else
        plan_command, _plan_at, _plan_reference_at = Assistant.plan_command, Assistant._plan_at, Assistant._plan_reference_at
        _replan_average, _plan_command_compiled = Assistant._replan_average, Assistant._plan_command_compiled

        def __init__(self, compiled):
            self.model, self.replan_ticks, self.start_fade_ticks = SimpleNamespace(dt=0.01), 10, 20
            self.plan = self._previous_plan = self._fade_from = self._commanded = self._ff_u = self._ff_S = None
            self._plan_fit, self._plan_tick, self._fade_ticks, self.tick, self.compiled = None, 0, 10, 0, compiled
            if not compiled:
                self._plan_command_compiled = lambda plan, t: None

        def install(self, plan, fade_ticks):  # Assistant._install_plan's bookkeeping
            self._previous_plan, self._plan_tick, self._fade_from = self.plan, self.tick, None
            if self.plan is not None and self._commanded is not None:
                zc, uc, Sc = self._commanded
                self._fade_from = (zc - self._plan_reference_at(self.plan, self.tick * 1e-3 - 1e-3), uc, Sc)
            self._fade_ticks, self.plan = fade_ticks, plan

    rng = np.random.default_rng(1919)
    calls = []
    for D in (3, 6):
        readers = (Reader(True), Reader(False))
        for tick in range(1, 400):
            if tick % 37 == 1:  # a new plan from around now
                T = int(rng.integers(2, 30))
                S = rng.normal(size=(T - 1, D, D))
                plan = SimpleNamespace(t0=tick * 1e-3 + rng.uniform(-0.02, 0.01), zeta=rng.normal(size=(T, 2 * D)),
                                       u=rng.normal(size=(T - 1, D)), Sigma_u=S @ S.transpose(0, 2, 1),
                                       K=rng.normal(size=(3, D, D)), Dm=rng.normal(size=(3, D, D)))
                fade_ticks = int(rng.integers(10, 40))
                for r in readers:
                    r.install(plan, fade_ticks)
            t = tick * 1e-3 + (rng.uniform(0.0, 0.4) if tick % 53 == 0 else 0.0)  # now and then past the plan's end
            outs = []
            for r in readers:
                r.tick = tick
                outs.append(r.plan_command(t))
            calls.append(readers[0]._ff_u is not None)
            for a, b in zip(*outs):
                assert a.tobytes() == b.tobytes()
            for a, b in zip(readers[0]._commanded, readers[1]._commanded):
                assert a.tobytes() == b.tobytes()
            assert readers[0]._ff_u.tobytes() == readers[1]._ff_u.tobytes() and readers[0]._ff_S.tobytes() == readers[1]._ff_S.tobytes()
            assert readers[0]._K_source[1] == readers[1]._K_source[1]
        assert readers[0]._plan_fit[4]  # the compiled path was the one taken
    assert sum(calls) >= 790
    ring_u, ring_S = np.zeros((10, 4)), np.zeros((10, 3, 3))  # a buffer of the wrong width: nothing written
    got = tick_kernels.plan_command(np.zeros((6, 6)), np.zeros((5, 3)), np.zeros((5, 3, 3)), 1, 0.5, False, tick_kernels.NO_PLAN, 0, 0.0,
                               tick_kernels.NO_VECTOR, tick_kernels.NO_VECTOR, tick_kernels.NO_MATRIX, 1.0, False, 1.0, ring_u, ring_S, 0)
    assert got[0] is False and not ring_u.any() and not ring_S.any()
    assert _fused_multiply_adds(tick_kernels.plan_command) == 0


@needs_numba
def test_compiled_command_filter_gives_the_numpy_paths_numbers_bit_for_bit(monkeypatch):
    """OperatorReader._filter through assistant/_kernels.command_filter equals its numpy path bit for
    bit (random commands of 1 and 2 hands, clutch presses now and then, stages and outputs over 300
    ticks); a stage buffer of the wrong width is left alone; no fused multiply-add."""
    from teleassist.assistant import _kernels as tick_kernels
    from teleassist.assistant import operator_input
    from teleassist.assistant.operator_input import OperatorReader

    rng = np.random.default_rng(1920)
    used = []
    compiled = operator_input.command_filter
    monkeypatch.setattr(operator_input, "command_filter", lambda *a: used.append(1) or compiled(*a))
    for hands in (("right",), ("left", "right")):
        D = 3 * len(hands)
        fast, slow = OperatorReader(hands, 1e-3), OperatorReader(hands, 1e-3, filter_hz=8.0)
        for tick in range(300):
            p, v = rng.normal(size=D) * 10.0 ** rng.uniform(-3, 1), rng.normal(size=D)
            press = tick == 0 or rng.random() < 0.02
            got = fast._filter(p.copy(), v.copy(), press)
            monkeypatch.setattr(operator_input, "HAVE_KERNEL", False)
            want = slow._filter(p.copy(), v.copy(), press)
            monkeypatch.setattr(operator_input, "HAVE_KERNEL", True)
            assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()
            assert fast._stages.tobytes() == slow._stages.tobytes()
    assert len(used) >= 580
    stages = np.zeros((2, 8))
    fits, _, _ = tick_kernels.command_filter(np.ones(3), np.ones(3), stages, 0.5)
    assert fits is False and not stages.any()
    assert _fused_multiply_adds(tick_kernels.command_filter) == 0


@needs_numba
def test_tick_kernels_warm_up_covers_the_signatures_of_a_trials_calls():
    """The assistant's warm-up loads the plan read's and the filter's kernels for the types a trial
    calls them with (no new signature in valve_turn shared's first 0.1 s: nothing compiled or loaded
    in its ticks)."""
    from teleassist.assistant import _kernels as tick_kernels
    from teleassist.scenarios import load_task
    from teleassist.scenarios.runner import run_trial

    tick_kernels.warm_up(3)
    before = (list(tick_kernels.plan_command.signatures), list(tick_kernels.command_filter.signatures))
    run_trial(load_task("valve_turn"), "shared", 0, duration=0.1, early_stop=False)
    assert (list(tick_kernels.plan_command.signatures), list(tick_kernels.command_filter.signatures)) == before


@needs_numba
def test_z2_and_bound_shift_kernels_have_one_signature_the_warm_ups():
    """The disagreement's z² and the QP's force bound shift are called by a trial's ticks with the types
    of the assistant's warm-up (one compiled signature each after a shared trial that holds the valve
    and tests the disagreement: nothing compiled in a tick)."""
    from teleassist.assistant import _kernels as tick_kernels
    from teleassist.assistant.intent import Disagreement
    from teleassist.robot import _kernels as robot_kernels
    from teleassist.scenarios import load_task
    from teleassist.scenarios.runner import run_trial

    calls = {"z2": 0, "shift": 0}
    z2, shift = Disagreement.__dict__["position_z2"].__func__, qpid.QPInverseDynamics._shift_bounds_by_forces

    def z2_counted(*a):
        calls["z2"] += 1
        return z2(*a)

    def shift_counted(self, *a):
        calls["shift"] += 1
        return shift(self, *a)

    Disagreement.position_z2, qpid.QPInverseDynamics._shift_bounds_by_forces = staticmethod(z2_counted), shift_counted
    try:
        run_trial(load_task("valve_turn"), "shared", 0)
    finally:
        Disagreement.position_z2, qpid.QPInverseDynamics._shift_bounds_by_forces = staticmethod(z2), shift
    assert calls["z2"] > 0 and calls["shift"] > 0, calls
    assert len(tick_kernels.position_z2.signatures) == 1 and len(robot_kernels.force_bound_shift.signatures) == 1


def _shift_bounds_numpy(layer, hand_forces, lb, ub):
    """QPInverseDynamics._shift_bounds_by_forces' numpy lines (the reference of its compiled path)."""
    T = layer.terms
    tau_ext = np.zeros(layer.nv)
    for name, f in hand_forces.items():
        i = T.index.get(name)
        f = np.asarray(f, dtype=float).reshape(-1)[:3]
        if i is None or f.shape != (3,) or not np.isfinite(f @ f) or not any(f.tolist()):
            continue
        tau_ext += T.J[i][:3].T @ f
    if not any(tau_ext.tolist()):
        return
    a_ext = qpid._solve(T.M, tau_ext)
    lb -= a_ext
    ub -= a_ext


@needs_numba
def test_compiled_force_bound_shift_gives_the_numpy_lines_bit_for_bit(talos):
    """The held objects' bound shift lb, ub −= M⁻¹ Σ J_pᵀ f through one compiled call
    (_kernels.force_bound_shift: numpy's matmul's cblas_dgemv and np.linalg.solve's dgesv of numpy's
    own OpenBLAS): the numbers of the numpy lines, bit for bit, at random states and forces over 8
    decades, with absent, zero, non-finite and unknown hands' forces; a singular M gives numpy's error."""
    from teleassist.robot import _kernels as K

    assert K.HAVE_NUMPY_BLAS
    layer = qpid.QPInverseDynamics(talos)
    assert layer._shift_kernel
    names = [h.name for h in talos.hands]
    rng = np.random.default_rng(20)
    import pinocchio as pin

    shifted = 0
    for k in range(300):
        q = pin.randomConfiguration(talos.model)
        layer.terms.update(q, rng.normal(size=talos.nv))
        forces = {}
        for name in names + ["nobody"]:
            u = rng.random()
            if u < 0.15:
                continue
            f = rng.normal(size=3) * 10.0 ** rng.uniform(-4, 4)
            if u < 0.25:
                f[:] = 0.0
            elif u < 0.3:
                f[int(rng.integers(3))] = np.nan
            elif u < 0.4:
                f[int(rng.integers(3))] = -0.0
            forces[name] = f if rng.random() < 0.8 else list(f)
        lb, ub = rng.normal(size=talos.nv), rng.normal(size=talos.nv)
        lb_ref, ub_ref, lb_in = lb.copy(), ub.copy(), lb.copy()
        _shift_bounds_numpy(layer, forces, lb_ref, ub_ref)
        layer._shift_bounds_by_forces(forces, lb, ub)
        assert lb.tobytes() == lb_ref.tobytes() and ub.tobytes() == ub_ref.tobytes(), k
        shifted += lb.tobytes() != lb_in.tobytes()
    assert 150 < shifted < 300  # most draws shift, some have no usable force
    # the solve alone: numpy's numbers on random systems, and a singular M takes numpy's path (its error)
    for _ in range(300):
        n = int(rng.integers(1, 40))
        A = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-4, 4)
        b = rng.normal(size=n)
        x = np.zeros(n)
        info = K.numpy_solve(A, b, np.zeros((n, n)), x, np.zeros(n, dtype=np.int64), np.zeros(4, dtype=np.int64))
        assert info == 0 and x.tobytes() == np.linalg.solve(A, b).tobytes()
    layer.terms.M[:] = 0.0
    with pytest.raises(np.linalg.LinAlgError):
        layer._shift_bounds_by_forces({names[0]: np.ones(3)}, np.zeros(talos.nv), np.zeros(talos.nv))


def _position_z2_numpy(x_op, cov_op, means, covs, candidates):
    """Disagreement.position_z2's numpy lines (the reference of its compiled path)."""
    import math

    if candidates.size == 0:
        return 0.0
    diff = x_op[None, :] - means[candidates]
    S = covs[candidates] + cov_op[None]
    m2 = np.einsum("ki,ki->k", diff, np.linalg.solve(S, diff[..., None])[..., 0])
    z2 = float(m2.min()) / x_op.shape[0]
    return z2 if math.isfinite(z2) else 0.0


@needs_numba
def test_compiled_position_z2_gives_the_numpy_lines_bit_for_bit():
    """The disagreement's z² (min over candidates of diffᵀ (Σ_k + Σ_op)⁻¹ diff / D) through one compiled
    call (_kernels.position_z2: np.linalg.solve's dgesv of numpy's OpenBLAS, einsum's two-lane sums):
    the numpy lines' number bit for bit for one and two hands (D = 3, 6) on random components over 8
    decades of scale, non-contiguous means (the tick's world means are a column slice), NaN and inf
    entries (z² 0), no candidate; a singular S gives numpy's error."""
    from teleassist.assistant import _kernels as K
    from teleassist.assistant.intent import Disagreement

    assert K.HAVE_Z2_KERNEL
    calls = []
    kernel = K.position_z2
    rng = np.random.default_rng(2020)
    try:
        K.position_z2 = lambda *a: calls.append(1) or kernel(*a)
        for _ in range(2000):
            D = 3 * int(rng.integers(1, 3))
            Kc = int(rng.integers(1, 12))
            scale = 10.0 ** rng.uniform(-4, 4)
            wide = rng.normal(size=(Kc, 2 * D)) * scale  # means[:, :D] of a wider array, as the tick's
            means = wide[:, :D]
            A = rng.normal(size=(Kc, D, D))
            covs = (A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(D)) * scale**2
            cov_op = float(10.0 ** rng.uniform(-6, 0)) * scale**2 * np.eye(D)
            x_op = rng.normal(size=D) * scale
            u = rng.random()
            if u < 0.03:
                x_op[int(rng.integers(D))] = np.nan
            elif u < 0.05:
                means[int(rng.integers(Kc)), int(rng.integers(D))] = np.inf
            candidates = np.flatnonzero(rng.random(Kc) < 0.6)
            ref = _position_z2_numpy(x_op, cov_op, means, covs, candidates)
            got = Disagreement.position_z2(x_op, cov_op, means, covs, candidates)
            assert type(got) is float and np.float64(got).tobytes() == np.float64(ref).tobytes()
        assert len(calls) > 1500  # the compiled path was taken (all but the empty candidate sets)
        covs = np.zeros((2, 3, 3))
        with pytest.raises(np.linalg.LinAlgError):
            Disagreement.position_z2(np.ones(3), np.zeros((3, 3)), np.zeros((2, 3)), covs, np.arange(2))
    finally:
        K.position_z2 = kernel
    assert _fused_multiply_adds(kernel) == 0


_NO_COMPILE_IN_TICKS = r'''
import json, sys
from numba.core.registry import CPUDispatcher
import teleassist.sim as tsim
from teleassist.robot import load_robot
from teleassist.scenarios.runner import run_trial


def signatures():
    out = {}
    for name, mod in list(sys.modules.items()):
        if name.startswith("teleassist") and mod is not None:
            for k, v in list(vars(mod).items()):
                if isinstance(v, CPUDispatcher) and v.__module__ == name:
                    out[name + "." + k] = [str(s) for s in v.signatures]
    return out


real_run, seen = tsim.run, {}


def run(*args, **kwargs):  # the world and the assistant are built (and warmed up): the ticks start here
    seen["before"] = signatures()
    log = real_run(*args, **kwargs)
    seen["after"] = signatures()
    return log


tsim.run = run
report = {}
for task, seed, robot, duration in json.loads(sys.argv[1]):
    run_trial(task, "shared", seed, "nominal", robot=None if robot is None else load_robot(robot), duration=duration)
    before, after = seen["before"], seen["after"]
    report[f"{task} {seed} {robot}"] = {k: s for k, s in after.items() if s != before.get(k, [])}
print("REPORT" + json.dumps(report))
'''


@needs_numba
def test_after_the_warm_ups_a_trials_ticks_and_steps_compile_no_kernel():
    """Every numba kernel a tick (Assistant.step, its QP, the arbiter) and the simulator's step call is
    compiled, or loaded from the cache, while the world and the assistant are built, for the very
    signature the run calls it with: in a fresh process, no teleassist dispatcher gains a signature
    inside the run (talos_upper's valve_turn shared, operator engaged from ~5.6 s: the torque-rate
    kernel from the second QP step on, the world's two step kernels, the compiled authority of the
    fusion; and 50 ticks of standing Talos: the whole-body QP's torque-rate and limit-disturbance
    kernels, the feet's release test; 50 ticks of a pose model: its plans' compiled read, first
    plain, then cross-faded). Before (5f3e319) a fresh process with no numba cache spent 2.9 s of
    tick 1 compiling them, 1.2 s of the first engaged tick compiling the authority, and a pose
    trial 5.3 s of tick 1 and 3.2 s of tick 10 compiling the plan read for writeable plans."""
    import json
    import os
    import subprocess
    import sys

    import teleassist

    trials = [["valve_turn", 0, None, None], ["valve_turn", 0, "talos", 0.05], ["valve_turn_pose", 0, None, 0.05]]
    env = {**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(teleassist.__file__)), "OPENBLAS_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", _NO_COMPILE_IN_TICKS, json.dumps(trials)], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.split("REPORT", 1)[1])
    assert report == {"valve_turn 0 None": {}, "valve_turn 0 talos": {}, "valve_turn_pose 0 None": {}}, report

