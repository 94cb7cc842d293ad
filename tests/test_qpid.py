"""QP inverse dynamics, one step at a time: exactness, limits, safety, input checks."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import InputError
from teleassist.robot import HandTarget, QPInverseDynamics, available_solvers, load_robot

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
SOLVERS = available_solvers() + [f"qpsolvers:{s}" for s in available_solvers()]


@pytest.fixture(scope="module")
def robots():
    return {name: load_robot(name) for name in ("talos_upper", "baxter")}


def _state(robot, seed):
    rng = np.random.default_rng(seed)
    q = robot.q_default + 0.1 * rng.standard_normal(robot.nq)
    v = 0.2 * rng.standard_normal(robot.nv)
    return q, v


def _achieved(robot, q, v, qdd, hand):
    """Classical acceleration (6,) of the hand's controlled point for q̈ (world axes)."""
    d = robot.model.createData()
    pin.forwardKinematics(robot.model, d, q, v, qdd)
    pin.updateFramePlacements(robot.model, d)
    return pin.getFrameClassicalAcceleration(robot.model, d, robot.hand(hand).tool_frame_id, LWA).vector


def _assert_no_bound_active(qp, q, v, res, margin=1e-3):
    lb, ub = qp.acceleration_bounds(q, v)
    assert np.all(res.qdd > lb + margin) and np.all(res.qdd < ub - margin)
    assert np.all(np.abs(res.tau) < qp.robot.tau_max * (1 - margin))


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("name", ["talos_upper", "baxter"])
def test_unconstrained_step_achieves_the_desired_hand_accelerations_exactly(robots, name, solver):
    robot = robots[name]
    qp = QPInverseDynamics(robot, solver=solver)
    for seed in range(3):
        q, v = _state(robot, seed)
        rng = np.random.default_rng(100 + seed)
        desired = {h: rng.uniform(-1, 1, 3) for h in ("left", "right")}  # m/s²
        res = qp.step(q, v, {h: HandTarget(acceleration=a) for h, a in desired.items()})
        assert res.status == "ok", res.reason
        _assert_no_bound_active(qp, q, v, res)
        for h, a in desired.items():
            np.testing.assert_allclose(_achieved(robot, q, v, res.qdd, h)[:3], a, atol=1e-6)
        tau_rnea = pin.rnea(robot.model, robot.model.createData(), q, v, res.qdd)
        assert np.max(np.abs(res.tau - tau_rnea)) <= 1e-6 * np.max(np.abs(tau_rnea))
        assert res.residual <= 1e-9


def test_angular_targets_are_achieved_too(robots):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    q, v = _state(robot, 7)
    desired = {"left": np.array([0.3, -0.2, 0.5, 0.4, -0.3, 0.2]), "right": np.array([-0.4, 0.1, 0.2, 0.0, 0.5, -0.2])}
    res = qp.step(q, v, {h: HandTarget(acceleration=a[:3], angular_acceleration=a[3:]) for h, a in desired.items()})
    assert res.status == "ok"
    _assert_no_bound_active(qp, q, v, res)
    for h, a in desired.items():
        np.testing.assert_allclose(_achieved(robot, q, v, res.qdd, h), a, atol=1e-6)


def test_reference_with_full_stiffness_commands_the_impedance_law(robots):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    q, v = _state(robot, 3)
    K = np.array([[300.0, 50.0, 0.0], [50.0, 200.0, 20.0], [0.0, 20.0, 100.0]])  # 1/s²
    D = 2.0 * np.sqrt(200.0) * np.eye(3)
    a_ff = np.array([0.1, 0.0, -0.2])
    d = robot.model.createData()
    pin.forwardKinematics(robot.model, d, q, v)
    p = robot.hand_placement(d, "left").translation
    p_ref = p + np.array([0.01, -0.005, 0.008])
    v_ref = np.array([0.0, 0.05, 0.0])
    res = qp.step(q, v, {"left": HandTarget(acceleration=a_ff, position=p_ref, velocity=v_ref, stiffness=K, damping=D)})
    _assert_no_bound_active(qp, q, v, res)
    pd = pin.getFrameVelocity(robot.model, d, robot.hand("left").tool_frame_id, LWA).linear
    expected = a_ff + K @ (p_ref - p) + D @ (v_ref - pd)
    np.testing.assert_allclose(res.commanded["left"], expected, atol=1e-9)
    np.testing.assert_allclose(_achieved(robot, q, v, res.qdd, "left")[:3], expected, atol=1e-6)


def test_without_targets_the_posture_task_pulls_towards_the_default_posture(robots):
    robot = robots["baxter"]
    qp = QPInverseDynamics(robot)
    q = robot.q_default + 0.05
    res = qp.step(q, np.zeros(robot.nv), {})
    expected = robot.qp["posture_stiffness"] * (robot.q_default - q)
    np.testing.assert_allclose(res.qdd, expected, rtol=1e-6)


@pytest.mark.parametrize("solver", available_solvers())
def test_huge_accelerations_saturate_the_torques_within_their_limits(robots, solver):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot, solver=solver)
    q, v = _state(robot, 1)
    res = qp.step(q, v, {"left": HandTarget(acceleration=[1e4, 0, 0]), "right": HandTarget(acceleration=[0, -1e4, 1e4])})
    assert res.status == "ok", res.reason
    assert np.all(np.abs(res.tau) <= robot.tau_max)
    assert np.max(np.abs(res.tau) / robot.tau_max) > 0.999  # some joint is at its limit
    assert res.bound_violation <= 1e-5  # solver tolerance before the final clip [N·m]


def test_absurd_accelerations_never_give_nan_or_torques_beyond_limits(robots):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    q, v = _state(robot, 2)
    res = qp.step(q, v, {"left": HandTarget(acceleration=[1e15, -1e15, 1e15])})
    assert np.all(np.isfinite(res.tau)) and np.all(np.abs(res.tau) <= robot.tau_max)
    assert res.status in ("ok", "fallback")
    assert (res.status == "fallback") == bool(res.reason)


def test_infeasible_limits_fall_back_to_gravity_compensation_and_damping(robots):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    q = robot.q_default.copy()
    v = 10.0 * robot.v_max  # braking to v_max within the horizon needs more torque than there is
    res = qp.step(q, v, {"left": HandTarget(acceleration=[0, 0, 0])})
    assert res.status == "fallback"
    assert "solver failed" in res.reason
    g = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q)
    D = robot.qp["fallback_damping"] * robot.tau_max
    np.testing.assert_allclose(res.tau, np.clip(g - D * v, -robot.tau_max, robot.tau_max), atol=1e-12)
    assert np.all(np.isfinite(res.qdd))


def test_a_solver_exception_is_reported_as_fallback(robots, monkeypatch):
    robot = robots["baxter"]
    qp = QPInverseDynamics(robot)

    def broken(*args):
        raise RuntimeError("out of memory")

    monkeypatch.setattr(qp.backend, "solve", broken)
    res = qp.step(robot.q_default, np.zeros(robot.nv), {})
    assert res.status == "fallback"
    assert "RuntimeError: out of memory" in res.reason
    assert np.all(np.abs(res.tau) <= robot.tau_max)


def test_a_solution_beyond_the_torque_bounds_is_rejected(robots, monkeypatch):
    robot = robots["baxter"]
    qp = QPInverseDynamics(robot)
    monkeypatch.setattr(qp.backend, "solve", lambda *a: (np.full(robot.nv, 1e3), True, ""))
    res = qp.step(robot.q_default, np.zeros(robot.nv), {})
    assert res.status == "fallback"
    assert "torque bound violated" in res.reason
    assert res.bound_violation > 1.0


def test_a_nan_solution_is_rejected(robots, monkeypatch):
    robot = robots["baxter"]
    qp = QPInverseDynamics(robot)
    monkeypatch.setattr(qp.backend, "solve", lambda *a: (np.full(robot.nv, np.nan), True, ""))
    res = qp.step(robot.q_default, np.zeros(robot.nv), {})
    assert res.status == "fallback" and "non-finite" in res.reason
    assert np.all(np.isfinite(res.tau))


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"acceleration": [np.nan, 0, 0]}, "non-finite"),
        ({"acceleration": [np.inf, 0, 0]}, "non-finite"),
        ({"acceleration": [0, 0]}, "shape (3,)"),
        ({"position": [0.4, 0.2, 0.0], "stiffness": -100.0}, "positive semi-definite"),
        ({"position": [0.4, 0.2, 0.0]}, "needs a stiffness"),
        ({}, "give an acceleration or a reference"),
        ({"acceleration": [0, 0, 0], "impedance": "spring"}, "impedance"),
        ({"acceleration": [0, 0, 0], "weight": -1.0}, "weight"),
        ({"position": [0.4, 0.2, 0.0], "stiffness": 1.0, "rotation": np.ones((3, 3)), "angular_stiffness": 1.0}, "rotation"),
    ],
)
def test_bad_hand_targets_are_rejected(kwargs, words):
    with pytest.raises(InputError, match=words.replace("(", r"\(").replace(")", r"\)")):
        HandTarget(**kwargs)


def test_the_ticks_oriented_target_is_the_constructors_and_checked_the_same_way():
    a, R = np.array([0.3, -2.0, 9.0]), pin.exp3(np.array([0.1, 0.2, -0.3]))
    fast = HandTarget.oriented(a, R, 40.0, 12.5)
    full = HandTarget(acceleration=a, rotation=R, angular_stiffness=40.0, angular_damping=12.5)
    assert set(vars(fast)) == set(vars(full))
    for name, value in vars(full).items():  # every field exactly equal (values and types)
        assert type(vars(fast)[name]) is type(value), name
        assert np.array_equal(vars(fast)[name], value) if isinstance(value, np.ndarray) else vars(fast)[name] == value, name
    for bad, words in (((np.array([np.nan, 0, 0]), R, 1.0, 1.0), "non-finite"), ((a, np.ones((3, 3)), 1.0, 1.0), "rotation"),
                       ((a, R, -1.0, 1.0), "positive semi-definite"), ((a[:2], R, 1.0, 1.0), "shape")):
        with pytest.raises(InputError, match=words):
            HandTarget.oriented(*bad)
    # rotation_checked (the tick passes the same, unchanged array it passed last tick): the same target
    again = HandTarget.oriented(a, R, 40.0, 12.5, rotation_checked=True)
    assert all(np.array_equal(vars(again)[k], v) if isinstance(v, np.ndarray) else vars(again)[k] == v for k, v in vars(fast).items())
    # it skips only the rotation's check of that very array: a copy or another shape is checked
    with pytest.raises(InputError, match="rotation"):
        HandTarget.oriented(a, np.ones((3, 3)).tolist(), 1.0, 1.0, rotation_checked=True)
    with pytest.raises(InputError):
        HandTarget.oriented(a, np.ones((2, 2)), 1.0, 1.0, rotation_checked=True)


def test_bad_state_and_unknown_hands_are_rejected(robots):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    q, v = robot.q_default, np.zeros(robot.nv)
    with pytest.raises(InputError, match="non-finite"):
        qp.step(np.full(robot.nq, np.nan), v, {})
    with pytest.raises(InputError, match=r"v: expected shape \(16,\)"):
        qp.step(q, np.zeros(3), {})
    with pytest.raises(InputError, match="no hand 'third'"):
        qp.step(q, v, {"third": HandTarget(acceleration=[0, 0, 0])})
    with pytest.raises(InputError, match="unknown solver"):
        QPInverseDynamics(robot, solver="gurobi-not-here")
    with pytest.raises(InputError, match="unknown setting"):
        QPInverseDynamics(robot, posture_gain=3.0)


def test_step_result_reports_timings_of_each_phase(robots):
    robot = robots["baxter"]
    res = QPInverseDynamics(robot).step(robot.q_default, np.zeros(robot.nv), {"left": HandTarget(acceleration=[0, 0, 0.1])})
    assert set(res.timings) == {"terms", "assembly", "solve", "checks", "total"}
    parts = sum(res.timings[k] for k in ("terms", "assembly", "solve", "checks"))
    assert parts == pytest.approx(res.timings["total"], rel=1e-6)


def test_a_far_reference_pulls_with_a_saturated_spring_but_full_damping(robots):
    """ẍ = sat(K (p_ref − p)) + D (v_ref − ṗ): the spring part is capped at max_hand_acceleration
    [m/s²] (direction kept), the damping part is not."""
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot, max_hand_acceleration=20.0)
    q, v = _state(robot, 4)
    qp.step(q, v, {})
    T = qp.terms
    p, pd = T.placement[0].translation.copy(), T.velocity[0, :3].copy()
    offset = np.array([2.0, 0.0, 1.0])
    res = qp.step(q, v, {"left": HandTarget(position=p + offset, stiffness=100.0, damping=20.0)})
    spring = 20.0 * offset / np.linalg.norm(offset)
    np.testing.assert_allclose(res.commanded["left"], spring - 20.0 * pd, atol=1e-9)


@pytest.mark.parametrize("name", ["talos_upper", "baxter"])
def test_random_states_and_targets_never_give_nan_or_torques_beyond_limits(robots, name):
    """Fuzz: 300 steps from random states (q up to 0.1 rad outside its limits, |q̇| up to 2 v_max)
    with random targets of magnitudes 1e-2 … 1e6 (accelerations, references, rotations)."""
    robot = robots[name]
    qp = QPInverseDynamics(robot)
    rng = np.random.default_rng(42)
    for _ in range(300):
        q = rng.uniform(robot.q_min - 0.1, robot.q_max + 0.1)
        v = rng.uniform(-2, 2, robot.nv) * robot.v_max
        targets = {}
        for hand in ("left", "right"):
            scale = 10.0 ** rng.uniform(-2, 6)
            kind = rng.integers(3)
            if kind == 0:
                targets[hand] = HandTarget(acceleration=scale * rng.standard_normal(3))
            elif kind == 1:
                targets[hand] = HandTarget(position=rng.standard_normal(3), stiffness=scale, damping=2 * np.sqrt(scale))
            else:
                R = pin.exp3(rng.standard_normal(3))
                targets[hand] = HandTarget(acceleration=rng.standard_normal(3), rotation=R, angular_stiffness=scale, angular_damping=1.0)
        res = qp.step(q, v, targets)
        assert np.all(np.isfinite(res.tau)) and np.all(np.isfinite(res.qdd))
        assert np.all(np.abs(res.tau) <= robot.tau_max)
        assert res.status in ("ok", "fallback")
        assert (res.status == "fallback") == bool(res.reason)


@pytest.mark.parametrize("name", ["talos_upper", "baxter"])
def test_compiled_and_numpy_assembly_build_the_same_qp(robots, name):
    """The numba kernels and the numpy reference path give the same QP data and torques (≤ 1e-10)."""
    robot = robots[name]
    fast = QPInverseDynamics(robot, assembly="numba")
    ref = QPInverseDynamics(robot, assembly="numpy")
    rng = np.random.default_rng(5)
    for k in range(40):
        q, v = _state(robot, 1000 + k)
        targets = {
            "left": HandTarget(acceleration=rng.standard_normal(3), weight=rng.uniform(0.5, 2.0, 3)),
            "right": HandTarget(
                position=rng.standard_normal(3) * 0.1 + 0.3,
                stiffness=np.diag(rng.uniform(10, 500, 3)),
                damping=20.0,
                rotation=pin.exp3(0.3 * rng.standard_normal(3)),
                angular_stiffness=50.0,
                angular_damping=10.0,
                impedance="force" if k % 2 else "acceleration",
            ),
        }
        a, b = fast.step(q, v, targets), ref.step(q, v, targets)
        for attr in ("_P", "_c", "_lb", "_ub", "_lo", "_hi"):
            np.testing.assert_allclose(getattr(fast, attr), getattr(ref, attr), rtol=1e-10, atol=1e-10, err_msg=attr)
        assert a.status == b.status
        np.testing.assert_allclose(a.tau, b.tau, rtol=1e-9, atol=1e-9)


def test_numpy_assembly_also_achieves_the_desired_accelerations(robots):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot, assembly="numpy")
    q, v = _state(robot, 11)
    desired = {"left": np.array([0.4, -0.1, 0.2]), "right": np.array([0.0, 0.3, -0.5])}
    res = qp.step(q, v, {h: HandTarget(acceleration=a) for h, a in desired.items()})
    _assert_no_bound_active(qp, q, v, res)
    for h, a in desired.items():
        np.testing.assert_allclose(_achieved(robot, q, v, res.qdd, h)[:3], a, atol=1e-6)


@pytest.mark.parametrize("name", ["talos_upper", "talos"])
def test_inverse_operational_space_inertia_is_j_minv_jt(name):
    """Λ⁻¹ = J M⁻¹ Jᵀ from the LAPACK Cholesky path equals the one through an explicit inverse to 1e-12
    (relative); the factor is lower triangular with L Lᵀ = M."""
    from teleassist.robot.qpid import DynamicsTerms

    robot = load_robot(name)
    T = DynamicsTerms(robot)
    q = pin.integrate(robot.model, robot.q_default, 0.3 * np.random.default_rng(2).standard_normal(robot.nv))
    T.update(q, np.zeros(robot.nv))
    L = T.cholesky()
    assert np.allclose(np.triu(L, 1), 0.0) and np.abs(L @ L.T - T.M).max() < 1e-10 * np.abs(T.M).max()
    for i in range(len(robot.hands)):
        J = T.J[i, :3]
        ref = J @ np.linalg.inv(T.M) @ J.T
        assert np.abs(T.inverse_lambda(i) - ref).max() < 1e-12 * (1.0 + np.abs(ref).max())


# issue 17, class 4: the fallback pushes a joint back inside its limits and says when it cannot hold


def test_the_fallback_pushes_a_joint_past_its_limit_back_inside(robots, monkeypatch):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    monkeypatch.setattr(qp.backend, "solve", lambda *a: (None, False, "forced"))
    iq = robot.joint_names.index("arm_right_4_joint")
    q = robot.q_default.copy()
    q[iq] = robot.q_max[iq] + 0.05  # 0.05 rad past the elbow's upper limit, at rest
    res = qp.step(q, np.zeros(robot.nv), {})
    g = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q)
    assert res.status == "fallback"
    assert res.tau[iq] == pytest.approx(max(g[iq] - 0.5 * robot.tau_max[iq], -robot.tau_max[iq]), abs=1e-9)
    assert res.qdd[iq] < 0.0  # accelerates back towards the limit
    others = np.arange(robot.nv) != iq
    np.testing.assert_allclose(res.tau[others], np.clip(g, -robot.tau_max, robot.tau_max)[others], atol=1e-12)


def test_the_fallback_says_when_gravity_needs_more_than_a_joint_can_give(robots, monkeypatch):
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    monkeypatch.setattr(qp.backend, "solve", lambda *a: (None, False, "forced"))
    # bent forward to the torso's limit, both arms stretched out sideways (found by a search over
    # postures within the limits: the torso then needs 1.5 times its limit against gravity)
    q = np.array([-0.57, 0.73, -1.09, 2.3, 0.2, -0.48, -1.39, 1.16, -0.24, 1.15, -2.02, -2.02, -0.23, -1.76, -1.02, 0.49])
    g = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q)
    assert np.any(np.abs(g) > robot.tau_max)  # the premise: this posture cannot be held
    res = qp.step(q, np.zeros(robot.nv), {})
    assert "cannot hold torso_2_joint against gravity" in res.reason
    assert np.all(np.abs(res.tau) <= robot.tau_max)


def test_a_held_objects_force_cannot_push_a_joint_through_its_limit_behind_the_qp(robots):
    # the wrist at 0.01 rad from its upper limit, at rest; the valve pushes the hand (30 N) the way
    # that turns the wrist into the stop. The joints' real acceleration is M⁻¹(τ − h + Jᵀf).
    robot = robots["talos_upper"]
    j = robot.joint_names.index("arm_right_7_joint")
    q = robot.q_default.copy()
    q[j] = robot.q_max[j] - 0.01
    v = np.zeros(robot.nv)
    d = robot.model.createData()
    pin.computeJointJacobians(robot.model, d, q)
    J = pin.getFrameJacobian(robot.model, d, robot.hand("right").tool_frame_id, LWA)[:3]
    f = 30.0 * J[:, j] / np.linalg.norm(J[:, j])
    M = pin.crba(robot.model, d, q)
    M = np.triu(M) + np.triu(M, 1).T
    h = pin.rnea(robot.model, d, q, v, np.zeros(robot.nv))
    target = {"right": HandTarget(acceleration=[0.0, 0.0, 0.0])}
    qp = QPInverseDynamics(robot)
    _, ub = qp.acceleration_bounds(q, v)

    def real_acceleration(res):
        return np.linalg.solve(M, res.tau - h + J.T @ f)

    blind = qp.step(q, v, target)
    assert real_acceleration(blind)[j] > ub[j] + 1.0  # the force alone drives the wrist into the stop
    aware = qp.step(q, v, target, hand_forces={"right": f})
    assert aware.status == "ok"
    assert real_acceleration(aware)[j] <= ub[j] + 1e-6


def test_the_torque_rate_term_spreads_a_commanded_step_and_converges_to_the_same_optimum(robots):
    """w_Δτ ‖τ − τ⁻‖²: a 4 m/s² step of both hands' commanded accelerations changes τ by less than
    half of the step the QP without it makes (talos_upper, w_Δτ = 0.1 [1/(N·m)²]), and held on the
    same state the torques reach that QP's optimum within 1e-3 N·m in 200 steps (it is a cost that
    pulls towards the last command, not a different optimum)."""
    robot = robots["talos_upper"]
    q, v = _state(robot, 0)
    before = {h: HandTarget(acceleration=np.zeros(3)) for h in ("left", "right")}
    after = {h: HandTarget(acceleration=np.array([0.0, 0.0, 4.0])) for h in ("left", "right")}
    plain = QPInverseDynamics(robot)
    tau0, tau1 = plain.step(q, v, before).tau, plain.step(q, v, after).tau
    full = float(np.max(np.abs(tau1 - tau0)))
    assert full > 1.0, full
    rated = QPInverseDynamics(robot, torque_rate_weight=0.1)
    start = rated.step(q, v, before).tau
    first = rated.step(q, v, after)
    assert first.status == "ok", first.reason
    assert float(np.max(np.abs(first.tau - start))) < 0.5 * full
    for _ in range(200):
        res = rated.step(q, v, after)
    np.testing.assert_allclose(res.tau, tau1, atol=1e-3)


def test_forgetting_the_last_command_makes_the_torque_rate_term_start_afresh(robots):
    """After ``forget_last_command`` the next step is exactly a fresh QP's first step (the
    torque-rate term has no τ⁻ yet): a reset robot is not pulled towards the last run's torques."""
    robot = robots["talos_upper"]
    q, v = _state(robot, 1)
    target = {h: HandTarget(acceleration=np.array([0.0, 0.0, 4.0])) for h in ("left", "right")}
    fresh = QPInverseDynamics(robot, torque_rate_weight=0.1).step(q, v, target).tau
    used = QPInverseDynamics(robot, torque_rate_weight=0.1)
    used.step(*_state(robot, 2), {h: HandTarget(acceleration=np.array([3.0, 0.0, 0.0])) for h in ("left", "right")})
    pulled = used.step(q, v, target).tau
    assert float(np.max(np.abs(pulled - fresh))) > 1e-3  # the term acts: the test can fail
    used.forget_last_command()
    np.testing.assert_array_equal(used.step(q, v, target).tau, fresh)


def test_scalar_orientation_gains_give_the_matrix_gains_numbers_bit_for_bit(robots):
    # HandTarget.oriented (the tick's target) carries its scalar gains k, d: commanded_acceleration
    # multiplies by them instead of by k I, d I; the command must be the same bytes as with the
    # gains given as 3 x 3 matrices (the general path), saturated spring or not, over random states
    robot = robots["talos_upper"]
    qp = QPInverseDynamics(robot)
    hand = robot.hands[0].name
    rng = np.random.default_rng(5)
    for seed in range(300):
        q, v = _state(robot, seed)
        v = v * rng.uniform(0.0, 30.0)
        qp.terms.update(q, v)
        a = rng.normal(size=3)
        R = pin.exp3(rng.normal(size=3) * rng.uniform(0.0, 3.0))
        k, d = float(rng.uniform(0.0, 500.0)), float(rng.uniform(0.0, 60.0))
        fast = HandTarget.oriented(a, R, k, d)
        assert fast._angular_gains == (k, d)
        full = HandTarget(acceleration=a, rotation=R, angular_stiffness=k * np.eye(3), angular_damping=d * np.eye(3))
        assert full._angular_gains is None  # matrices given: the matrix products
        i = qp.terms.index[hand]
        assert qp.commanded_acceleration(i, fast).tobytes() == qp.commanded_acceleration(i, full).tobytes()


def _hold_hand_still(robot, qp, q, seconds, dt=1e-3):
    """Integrate the QP's q̈ (no simulator: the rigid model) with the right hand held at its pose by a
    6-D impedance reference; returns (q, hand position drift [m], hand rotation drift [rad])."""
    m, d = robot.model, robot.model.createData()
    fid = robot.hand("right").tool_frame_id
    pin.framesForwardKinematics(m, d, q)
    p0, R0 = d.oMf[fid].translation.copy(), d.oMf[fid].rotation.copy()
    target = {"right": HandTarget(position=p0, stiffness=400.0, damping=40.0, rotation=R0, angular_stiffness=400.0, angular_damping=40.0)}
    v = np.zeros(robot.nv)
    for _ in range(int(round(seconds / dt))):
        res = qp.step(q, v, target)
        assert res.status == "ok"
        v = v + dt * res.qdd
        q = q + dt * v
    pin.framesForwardKinematics(m, d, q)
    return q, float(np.linalg.norm(d.oMf[fid].translation - p0)), float(np.linalg.norm(pin.log3(R0.T @ d.oMf[fid].rotation)))


def test_a_6d_hold_moves_a_joint_near_its_limit_away_through_the_null_space(robots):
    """Joint-limit avoidance (robot file [qp] limit_avoidance_margin / _stiffness): the right hand held
    still as a 6-D target with arm_right_7_joint 0.03 rad from its stop; within 1 s the arm's
    redundancy takes the wrist ≥ 0.08 rad inside (measured 0.097) while the hand stays within
    2 mm / 0.02 rad; with the term off the posture's pulls on the other joints keep it within
    0.04 rad of the stop (measured 0.032: the wrist's own pull back to its default is balanced by
    theirs). A 3-D target (a free wrist) is not affected: the posture's reference is q_default itself."""
    robot = robots["talos_upper"]
    assert robot.qp["limit_avoidance_margin"] > 0 and robot.qp["limit_avoidance_stiffness"] > 0
    j = robot.joint_names.index("arm_right_7_joint")
    q0 = robot.q_default.copy()
    q0[j] = robot.q_max[j] - 0.03
    on = QPInverseDynamics(robot)
    off = QPInverseDynamics(robot, limit_avoidance_margin=0.0)
    q_on, dp_on, dr_on = _hold_hand_still(robot, on, q0.copy(), 1.0)
    q_off, dp_off, dr_off = _hold_hand_still(robot, off, q0.copy(), 1.0)
    assert robot.q_max[j] - q_on[j] >= 0.08
    assert robot.q_max[j] - q_off[j] <= 0.04
    assert dp_on < 2e-3 and dr_on < 0.02 and dp_off < 2e-3 and dr_off < 0.02
    assert on.posture_reference(q0, {"right": HandTarget(acceleration=[0.0, 0.0, 0.0])}) is on.q_default
    assert on.posture_reference(q0, {"right": HandTarget(acceleration=[0.0, 0.0, 0.0], angular_acceleration=[0.0, 0.0, 0.0])}) is not on.q_default


def _arm_right_2_on_its_limit(robots):
    """talos_upper at its default posture with arm_right_2 on its upper limit, at rest: (robot, the
    joint's index, q, q̇)."""
    robot = robots["talos_upper"]
    j = robot.joint_names.index("arm_right_2_joint")
    q = np.array(robot.q_default, dtype=float)
    q[j] = robot.q_max[j]
    return robot, j, q, np.zeros(robot.nv)


@pytest.mark.parametrize("assembly", ["numba", "numpy"])
def test_a_joint_pinned_on_its_limit_leaves_the_posture_no_hold_on_the_hand(robots, assembly):
    """arm_right_2 on its upper limit (q̇ = 0: its q̈ bound is 0), the posture holding the current
    configuration, a hand acceleration the pinned joint would give (5 m/s² along its column of J):
    the other joints can give it. With the posture projected on all the joints' J̃ the posture
    penalised their replacing motion (1.78 m/s² short on 5f3e319); with the clamped joint left out
    of the projector the hand gets what the QP without posture gives (9e-8 m/s²), and the joint stays
    on its bound. The same QP with ``clamped_posture=0`` is the old one."""
    if assembly == "numba" and not _kernels_have_numba():
        pytest.skip("numba not importable")
    robot, j, q, v = _arm_right_2_on_its_limit(robots)

    def hand_error(**settings):
        qp = QPInverseDynamics(robot, assembly=assembly, **settings)
        qp.q_default = q.copy()
        qp.terms.update(q, v)
        i = qp.terms.index["right"]
        column = qp.terms.J[i, :3, j].copy()
        a = 5.0 * column / np.linalg.norm(column)
        res = qp.step(q, v, {"right": HandTarget(acceleration=a)})
        assert res.status == "ok"
        lb, ub = qp.acceleration_bounds(q, v)
        assert ub[j] == 0.0 and res.qdd[j] <= ub[j] + 1e-7
        return float(np.linalg.norm(_achieved(robot, q, v, res.qdd, "right")[:3] - a))

    without = hand_error(posture=0.0)
    assert without < 1e-6
    assert hand_error(clamped_posture=1.0) < without + 1e-6  # the posture no longer costs the hand anything
    assert hand_error(clamped_posture=0.0) > 1.0  # what it cost before (1.78 m/s²)


def test_without_a_joint_on_a_position_limit_the_clamped_posture_changes_nothing(robots):
    """Random states and targets away from the limits: the step with ``clamped_posture`` on is the one
    without it, bit for bit."""
    robot = robots["talos_upper"]
    on, off = QPInverseDynamics(robot, clamped_posture=1.0), QPInverseDynamics(robot, clamped_posture=0.0)
    lo, hi = np.asarray(robot.q_min) + 0.3, np.asarray(robot.q_max) - 0.3
    for seed in range(20):
        q, v = _state(robot, seed)
        q = np.where(lo < hi, np.clip(q, lo, hi), 0.5 * (lo + hi))  # 0.3 rad inside every limit
        a = np.random.default_rng(100 + seed).standard_normal(3)
        targets = {"right": HandTarget(acceleration=a), "left": HandTarget(acceleration=-a)}
        r1, r0 = on.step(q, v, targets), off.step(q, v, targets)
        assert r0.status == "ok" and not on._clamped(q, v, r0.qdd, *on.acceleration_bounds(q, v))
        assert np.array_equal(r1.tau, r0.tau) and np.array_equal(r1.qdd, r0.qdd)


def test_the_clamped_posture_kernel_builds_the_numpy_qp(robots):
    """The compiled clamped_posture and the numpy reference give the same step (1e-9 rad/s²) for a
    joint pinned on its limit (the set-up of the test above)."""
    if not _kernels_have_numba():
        pytest.skip("numba not importable")
    robot, j, q, v = _arm_right_2_on_its_limit(robots)
    out = []
    for assembly in ("numba", "numpy"):
        qp = QPInverseDynamics(robot, assembly=assembly, clamped_posture=1.0)
        qp.q_default = q.copy()
        qp.terms.update(q, v)
        i = qp.terms.index["right"]
        a = 5.0 * qp.terms.J[i, :3, j] / np.linalg.norm(qp.terms.J[i, :3, j])
        res = qp.step(q, v, {"right": HandTarget(acceleration=a)})
        assert res.status == "ok" and qp._scale[j] == 0.0  # the clamped re-solve ran, the joint pinned
        out.append(res.qdd)
    assert np.abs(out[0] - out[1]).max() < 1e-9


def _arm_right_1_onto_its_limit(robot, qp, seed):
    """talos_upper at rest, the posture's reference 0.15 rad off in every joint, a seeded 6-D hand
    acceleration; arm_right_1 moved onto its upper limit in 401 steps of 0.25 mrad (no torque-rate
    term; on the way the solution puts arm_right_2 on its bound): the largest |Δτ| [N·m] between
    neighbouring states."""
    j = robot.joint_names.index("arm_right_1_joint")
    q0 = np.array(robot.q_default, dtype=float)
    rng = np.random.default_rng(seed)
    target = {"right": HandTarget(acceleration=3.0 * rng.standard_normal(3), angular_acceleration=10.0 * rng.standard_normal(3))}
    qp.q_default = q0 + 0.15 * np.cos(np.arange(robot.nv) + seed)
    taus = []
    for d in np.linspace(0.1, 0.0, 401):
        q = q0.copy()
        q[j] = robot.q_max[j] - d
        qp.forget_last_command()
        res = qp.step(q, np.zeros(robot.nv), target)
        assert res.status == "ok", res.reason
        taus.append(res.tau)
    return float(np.abs(np.diff(np.array(taus), axis=0)).max())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_clamped_posture_fades_a_joint_in_as_it_lands_on_its_limit(robots, seed):
    """The clamped posture switched in one step as arm_right_2 landed on its bound: τ jumped by
    8.0-9.7 N·m between two states 0.25 mrad apart (as the hard switch does with
    ``clamped_posture_band=0``; valve_turn teleop: 11.7 N·m in one tick). Faded over the band
    (5 rad/s² of slack) the largest step is 0.16-0.35 N·m (without the clamped posture 0.06-0.07)."""
    robot = robots["talos_upper"]
    assert robot.qp["clamped_posture_band"] == 5.0
    smooth = _arm_right_1_onto_its_limit(robot, QPInverseDynamics(robot, clamped_posture=1.0), seed)
    switched = _arm_right_1_onto_its_limit(robot, QPInverseDynamics(robot, clamped_posture=1.0, clamped_posture_band=0.0), seed)
    assert smooth < 0.5
    assert switched > 5.0


def test_the_faded_clamped_posture_kernel_builds_the_numpy_qp(robots):
    """The compiled clamped_posture and the numpy reference agree (1e-9 rad/s²) with a joint partly
    faded out of the projector (0 < s_j < 1)."""
    if not _kernels_have_numba():
        pytest.skip("numba not importable")
    robot = robots["talos_upper"]
    j = robot.joint_names.index("arm_right_1_joint")
    q = np.array(robot.q_default, dtype=float)
    q[j] = robot.q_max[j] - 0.085  # arm_right_2 within the band of its bound (s = 0.40)
    k = robot.joint_names.index("arm_right_2_joint")
    rng = np.random.default_rng(0)
    target = {"right": HandTarget(acceleration=3.0 * rng.standard_normal(3), angular_acceleration=10.0 * rng.standard_normal(3))}
    out = []
    for assembly in ("numba", "numpy"):
        qp = QPInverseDynamics(robot, assembly=assembly, clamped_posture=1.0)
        qp.q_default = np.array(robot.q_default, dtype=float) + 0.15 * np.cos(np.arange(robot.nv))
        res = qp.step(q, np.zeros(robot.nv), target)
        assert res.status == "ok" and 0.0 < qp._scale[k] < 1.0  # faded, neither free nor pinned
        out.append(res.qdd)
    assert np.abs(out[0] - out[1]).max() < 1e-9


def _kernels_have_numba() -> bool:
    from teleassist.robot import _kernels

    return _kernels.HAVE_NUMBA
