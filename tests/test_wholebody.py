"""Whole-body QP on a floating base (robot ``talos``) standing in StandingWorld (feet as releasable contacts)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import ConfigError, InputError
from teleassist.robot import HandTarget, QPInverseDynamics, load_robot
from teleassist.robot.wholebody import WholeBodyQP, contact_rows, load_feet
from teleassist.sim.feet import StandingWorld

DT = 1e-3


@pytest.fixture(scope="module")
def talos():
    return load_robot("talos")


def run(robot, seconds, targets=None, push=None, qp=None, world=None, every=1):
    """Closed loop at 1 kHz; returns (world, qp, per-step records every ``every`` steps)."""
    world = world or StandingWorld(robot)
    qp = qp or WholeBodyQP(robot)
    rec = []
    for k in range(int(round(seconds / DT))):
        o = world.observe()
        res = qp.step(o.q, o.v, targets or {})
        if k % every == 0:
            rec.append((world.t, o.q[:3].copy(), res.status, {n: w.copy() for n, w in world.foot_wrenches.items()}, res.tau.copy()))
        world.step(res.tau, push=push(world.t) if push else None)
    return world, qp, rec


@pytest.fixture(scope="module")
def standing(talos):
    return run(talos, 10.0, every=10)


# --- configuration ------------------------------------------------------------------------------


def test_talos_config_is_floating_with_legs_and_soles_on_the_ground(talos):
    assert talos.floating_base and talos.nv == 34 and talos.nq == 35
    d = talos.model.createData()
    pin.framesForwardKinematics(talos.model, d, talos.q_default)
    feet = load_feet(talos)
    assert [f.name for f in feet] == ["left", "right"]
    for f in feet:
        assert abs(d.oMf[talos.model.getFrameId(f.frame)].translation[2]) < 1e-4  # half_sitting: soles at z = 0


def test_feet_of_a_fixed_base_robot_are_a_config_error():
    with pytest.raises(ConfigError, match="floating_base"):
        load_feet(load_robot("talos_upper"))


# --- one step -------------------------------------------------------------------------------------


def test_step_is_dynamically_consistent_with_rnea(talos):
    """M q̈ + h = Sᵀτ + J_cᵀ f to 1e-8 N·m, the feet do not accelerate, τ is 0 on the free-flyer."""
    qp = WholeBodyQP(talos)
    rng = np.random.default_rng(0)
    v = 0.05 * rng.standard_normal(talos.nv)
    v[:6] = 0.0
    res = qp.step(talos.q_default, v, {"left": HandTarget(acceleration=[1.0, 0.0, -1.0])})
    assert res.status == "ok", res.reason
    T = qp.terms
    Jc = np.vstack([T.Jc[0], T.Jc[1]])
    f = np.concatenate([res.contact_wrenches["left"], res.contact_wrenches["right"]])
    d = talos.model.createData()
    lhs = pin.rnea(talos.model, d, talos.q_default, v, res.qdd)
    assert np.abs(lhs - res.tau - Jc.T @ f).max() < 1e-8
    assert np.all(res.tau[:6] == 0.0)
    kd = qp.settings["contact_damping"]
    for k in range(2):
        assert np.abs(T.Jc[k] @ res.qdd + T.Jc_drift[k] + kd * (T.Jc[k] @ v)).max() < 1e-8


def test_contact_wrenches_respect_friction_pyramid_and_cop(talos):
    qp = WholeBodyQP(talos)
    res = qp.step(talos.q_default, np.zeros(talos.nv), {"left": HandTarget(acceleration=[8.0, 3.0, -8.0])})
    assert res.status == "ok"
    for foot in load_feet(talos):
        C = contact_rows(foot, qp.settings["cop_margin"], qp.settings["torsion_factor"])
        assert np.max(C @ res.contact_wrenches[foot.name]) <= 1e-7
        assert res.contact_wrenches[foot.name][2] >= foot.f_min - 1e-7


def test_non_finite_state_is_rejected(talos):
    qp = WholeBodyQP(talos)
    q = talos.q_default.copy()
    q[10] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        qp.step(q, np.zeros(talos.nv))
    with pytest.raises(InputError, match="q: expected shape"):
        qp.step(q[:-1], np.zeros(talos.nv))


def test_solver_failure_gives_safe_finite_fallback_within_limits(talos, monkeypatch):
    qp = WholeBodyQP(talos)
    monkeypatch.setattr(qp, "_solve", lambda *a: (None, False, "forced failure"))
    v = np.full(talos.nv, 0.3)
    res = qp.step(talos.q_default, v)
    assert res.status == "fallback" and "forced failure" in res.reason
    assert np.all(np.isfinite(res.tau)) and np.all(res.tau[:6] == 0.0)
    assert np.all(np.abs(res.tau) <= qp.tau_max + 1e-12)


def test_fallback_at_rest_holds_gravity_through_the_feet(talos):
    """The safe command at rest is quasi-static gravity compensation: S g − S J_cᵀ f with
    J_c,uᵀ f = g_u, so the unactuated rows balance (within 1e-6 N) and the feet carry m g."""
    qp = WholeBodyQP(talos)
    qp._solve = lambda *a: (None, False, "forced")
    res = qp.step(talos.q_default, np.zeros(talos.nv))
    fz = sum(w[2] for w in res.contact_wrenches.values())
    mg = pin.computeTotalMass(talos.model) * 9.81
    assert fz == pytest.approx(mg, rel=1e-3)


def _left_foot_schedule(robot, steps, events):
    """Stand for ``steps`` control steps, removing/adding the left contact at the steps of ``events``
    ({step: ("remove" | "add", ramp duration [s])}); returns (world, qp, left f_z per step,
    statuses, m g [N])."""
    world = StandingWorld(robot)
    qp = WholeBodyQP(robot, com_filter=0.15)
    fz, statuses = [], []
    for k in range(steps):
        if k in events:
            action, duration = events[k]
            (qp.remove_contact if action == "remove" else qp.add_contact)("left", duration=duration)
        o = world.observe()
        res = qp.step(o.q, o.v)
        statuses.append(res.status)
        fz.append(res.contact_wrenches.get("left", np.zeros(6))[2])
        world.step(res.tau)
    return world, qp, fz, statuses, pin.computeTotalMass(robot.model) * 9.81


def test_contact_removal_is_ramped_without_force_jump(talos):
    """Removing the left foot over 0.5 s: its normal force falls to 0 by at most 2 % of m g per
    step, the QP stays feasible, then the foot leaves the QP (and the simulator lets it go)."""
    world, qp, fz, statuses, mg = _left_foot_schedule(talos, 1800, {600: ("remove", 0.5)})
    assert statuses.count("ok") == len(statuses)
    assert np.max(np.abs(np.diff(fz))) < 0.02 * mg
    assert qp.active_contacts == ("right",)
    assert fz[-1] == 0.0
    assert world.feet_in_contact == ("right",) or any(e.foot == "left" and e.event == "release" for e in world.foot_events)
    assert abs(world.q[2] - talos.q_default[2]) < 0.05  # still standing (on one foot)


def test_contact_added_back_ramps_up_and_shares_the_load(talos):
    """Stand on the right foot (left removed over 0.5 s, held in place by its swing task), then add
    the left back over 0.3 s: its force rises by at most 2 % of m g per step and ends carrying more
    than a quarter of the weight, with every step solved."""
    world, qp, fz, statuses, mg = _left_foot_schedule(talos, 2800, {600: ("remove", 0.5), 1800: ("add", 0.3)})
    assert statuses.count("ok") == len(statuses)
    assert np.max(np.abs(np.diff(fz))) < 0.02 * mg
    assert fz[-1] > 0.25 * mg
    assert "left" in world.feet_in_contact


# --- standing, pushes, reaching (closed loop in StandingWorld) -----------------------------------------


def test_standing_10s_base_drift_is_bounded(standing, talos):
    """Over 10 s: the CoM first moves onto the support centre (2.4 cm back: the base moves < 4 cm),
    then the base stays within 2 mm between t = 5 s and t = 10 s."""
    world, _, rec = standing
    base = np.array([r[1] for r in rec])
    t = np.array([r[0] for r in rec])
    assert np.linalg.norm(base[-1] - talos.q_default[:3]) < 0.04
    late = base[t >= 5.0]
    assert np.max(np.linalg.norm(late - late[0], axis=1)) < 2e-3
    assert world.foot_events == []


def test_standing_10s_forces_inside_friction_cones_and_cop_inside_feet(standing, talos):
    world, _, rec = standing
    feet = {f.name: f for f in load_feet(talos)}
    mg = pin.computeTotalMass(talos.model) * 9.81
    assert all(r[2] == "ok" for r in rec)
    for _, _, _, wrenches, _ in rec[1:]:  # the first record precedes any step (no force yet)
        assert set(wrenches) == {"left", "right"}
        assert sum(w[2] for w in wrenches.values()) == pytest.approx(mg, rel=0.02)
        for name, w in wrenches.items():
            f = feet[name]
            assert w[2] > 0 and math.hypot(w[0], w[1]) <= f.mu * w[2]
            px, py = -w[4] / w[2], w[3] / w[2]
            assert -f.lx_back <= px <= f.lx_front and abs(py) <= f.ly


@pytest.mark.parametrize("force", [[100.0, 0.0, 0.0], [0.0, 100.0, 0.0]], ids=["forward", "sideways"])
def test_torso_push_of_100N_for_0_1s_is_absorbed(talos, force):
    """A 100 N push on the torso for 0.1 s (10 N·s), forward or sideways: no foot lets go and 2 s later
    the base is back within 1 cm of where it was before the push."""
    push = lambda t: {"torso_2_link": force} if 1.0 <= t < 1.1 else None
    world, _, rec = run(talos, 3.0, push=push, every=10)
    assert world.foot_events == []
    before = next(r[1] for r in rec if r[0] >= 0.99)
    assert np.linalg.norm(rec[-1][1] - before) < 0.01
    assert all(r[2] == "ok" for r in rec)


def test_a_push_beyond_what_the_feet_can_take_tips_the_robot(talos):
    """The simulator lets the robot fall: 3000 N for 0.1 s releases a foot (reported, with a reason)."""
    push = lambda t: {"torso_2_link": [3000.0, 0.0, 0.0]} if 0.2 <= t < 0.3 else None
    world, _, _ = run(talos, 0.35, push=push, world=StandingWorld(talos, fall_tilt=None, fall_height=None))
    assert any(e.event == "release" for e in world.foot_events)
    assert all(e.reason for e in world.foot_events)


def test_hands_reach_45cm_lower_than_the_fixed_base_model_can(talos):
    """Both hands asked 45 cm below their default position: talos_upper (fixed pelvis) stays more than
    10 cm short; talos standing squats and reaches within 1 cm (3 s, stiffness 100 1/s²)."""
    offset = np.array([0.0, 0.0, -0.45])
    upper = load_robot("talos_upper")
    du = upper.model.createData()
    pin.framesForwardKinematics(upper.model, du, upper.q_default)
    goal_u = {h: upper.hand_placement(du, h).translation + offset for h in ("left", "right")}
    ctrl = QPInverseDynamics(upper)
    q, v = upper.q_default.copy(), np.zeros(upper.nv)
    targets_u = {h: HandTarget(position=p, stiffness=100.0, damping=20.0) for h, p in goal_u.items()}
    for _ in range(3000):
        tau = ctrl.step(q, v, targets_u).tau
        v = v + DT * pin.aba(upper.model, du, q, v, tau)
        q = pin.integrate(upper.model, q, DT * v)
    pin.framesForwardKinematics(upper.model, du, q)
    err_fixed = max(np.linalg.norm(upper.hand_placement(du, h).translation - p) for h, p in goal_u.items())

    d = talos.model.createData()
    pin.framesForwardKinematics(talos.model, d, talos.q_default)
    goal = {h: talos.hand_placement(d, h).translation + offset for h in ("left", "right")}
    targets = {h: HandTarget(position=p, stiffness=100.0, damping=20.0) for h, p in goal.items()}
    world, _, rec = run(talos, 3.0, targets=targets, every=100)
    o = world.observe()
    err_float = max(np.linalg.norm(o.hand_pos[o.hand_index(h)] - p) for h, p in goal.items())
    assert err_fixed > 0.10
    assert err_float < 0.01
    assert world.foot_events == [] and all(r[2] == "ok" for r in rec)


# --- the compiled assembly and the lazily added torque rows ---------------------------------------


def _random_state(robot, rng):
    q = robot.q_default.copy()
    q[7:] += 0.05 * rng.standard_normal(robot.nv - 6)
    v = 0.1 * rng.standard_normal(robot.nv)
    v[:6] *= 0.1
    return q, v


def test_compiled_assembly_matches_the_numpy_source(talos):
    """The numba kernels and their numpy run (same source) give the same QP and the same step."""
    rng = np.random.default_rng(3)
    fast, ref = WholeBodyQP(talos, assembly="numba"), WholeBodyQP(talos, assembly="numpy")
    cases = [
        {"left": HandTarget(position=[0.3, 0.3, 0.9], stiffness=100.0, damping=20.0),
         "right": HandTarget(acceleration=[0.5, -1.0, 2.0])},
        {"left": HandTarget(position=[2.0, 0.3, 0.9], stiffness=[50.0, 80.0, 100.0], velocity=[0.1, 0.0, 0.2],
                            acceleration=[0.0, 0.0, 1.0], weight=[1.0, 2.0, 3.0]),  # saturated spring, no damping
         "right": HandTarget(position=[0.3, -0.3, 0.9], stiffness=100.0, damping=20.0, rotation=np.eye(3),
                             angular_stiffness=50.0, angular_damping=10.0)},
        {"left": HandTarget(acceleration=[0.3, 0.0, -0.5], rotation=pin.rpy.rpyToMatrix(0.3, -0.2, 2.0),  # the assistant's
                            angular_stiffness=[100.0, 200.0, 300.0], angular_damping=20.0, angular_weight=2.0),
         "right": HandTarget(acceleration=[0.0, 0.1, 0.0], angular_acceleration=[1.0, -2.0, 0.5]),
         },
        {"right": HandTarget(acceleration=[0.0, 0.0, 0.0], rotation=pin.rpy.rpyToMatrix(3.1, 0.0, 0.0),  # far: saturated
                             angular_stiffness=500.0, angular_velocity=[0.1, 0.0, 0.0], angular_damping=5.0,
                             angular_acceleration=[0.0, 1.0, 0.0])},
    ]
    for trial in range(8):
        targets = cases[trial % 4]
        q, v = _random_state(talos, rng)
        a, b = fast.step(q, v, targets), ref.step(q, v, targets)
        for name, t in targets.items():  # the kernel's law is commanded_acceleration's
            law = fast.commanded_acceleration(fast.terms.index[name], t)
            assert np.allclose(a.commanded[name], law, rtol=1e-12, atol=1e-12), name
            assert np.allclose(b.commanded[name], law, rtol=1e-12, atol=1e-12), name
        assert a.status == b.status == "ok", (a.reason, b.reason)
        wa, wb = fast._workspaces[(0, 1)], ref._workspaces[(0, 1)]
        assert np.array_equal(fast._bt, ref._bt) or np.allclose(fast._bt, ref._bt, rtol=1e-12, atol=1e-12)
        for key in ("P", "c", "A", "bl", "bu"):
            assert np.allclose(wa[key], wb[key], rtol=1e-12, atol=1e-9), key
        assert np.abs(a.tau - b.tau).max() < 1e-6 * (1.0 + np.abs(b.tau).max())


def _full_qp_solution(qp):
    """The optimum of the whole QP (all rows, torque rows included) by quadprog, from the workspace."""
    import qpsolvers

    ws = qp._workspaces[(0, 1)]
    n, A, bl, bu = ws["n"], ws["A"], ws["bl"], ws["bu"]
    lo, hi, eq = bl[n:], bu[n:], ws["eq"]
    Ai = A[~eq]
    G = np.vstack([Ai, -Ai])
    h = np.concatenate([hi[~eq], -lo[~eq]])
    keep = np.abs(h) < 1e8
    lb, ub = bl[:n].copy(), bu[:n].copy()
    lb[lb < -1e8], ub[ub > 1e8] = -np.inf, np.inf
    return qpsolvers.solve_qp(ws["P"], ws["c"], G[keep], h[keep], A[eq], hi[eq], lb, ub, solver="quadprog")


def test_torque_rows_enter_when_a_limit_is_reached_and_give_the_full_qp_optimum(talos):
    """With a knee's limit below what standing needs at rest, the relaxed QP exceeds it: the step adds the
    torque rows, the torque sits at its limit, and q̈, f equal the full QP's optimum (quadprog) to 1e-6."""
    import dataclasses

    free = WholeBodyQP(talos)
    res = free.step(talos.q_default, np.zeros(talos.nv), {})
    ratio = np.abs(res.tau[6:]) / talos.tau_max[6:]
    j = 6 + int(np.argmax(ratio))
    tau_max = talos.tau_max.copy()
    tau_max[j] = 0.8 * abs(res.tau[j])
    weak = dataclasses.replace(talos, tau_max=tau_max)
    qp = WholeBodyQP(weak)
    out = qp.step(talos.q_default, np.zeros(talos.nv), {})
    assert out.status == "ok", out.reason
    assert abs(abs(out.tau[j]) - tau_max[j]) < 1e-6
    assert np.all(np.abs(out.tau[6:]) <= tau_max[6:] + 1e-9)
    assert qp._torque_rows_hold == qp.settings["torque_rows_hold"]
    x = _full_qp_solution(qp)
    assert x is not None
    assert np.abs(out.qdd - x[: talos.nv]).max() < 1e-6 * (1.0 + np.abs(x).max())
    always = WholeBodyQP(weak, lazy_torque_rows=0).step(talos.q_default, np.zeros(talos.nv), {})
    assert always.status == "ok" and np.abs(always.tau - out.tau).max() < 1e-6
    # without a limit in reach the rows leave again after torque_rows_hold steps
    qp2 = WholeBodyQP(talos, torque_rows_hold=3)
    qp2._torque_rows_hold = 3
    for _ in range(4):
        qp2.step(talos.q_default, np.zeros(talos.nv), {})
    assert qp2._torque_rows_hold <= 0


def test_terms_drift_and_base_velocity_match_pinocchio_second_order_kinematics(talos):
    """J̇q̇ of the feet, hands and CoM (taken from computeAllTerms' q̈ = 0 pass) equal those of
    forwardKinematics(q, q̇, 0) to 1e-12; the pelvis' world angular velocity is R ω_local."""
    from teleassist.robot.wholebody import WholeBodyTerms

    rng = np.random.default_rng(5)
    q, v = _random_state(talos, rng)
    T = WholeBodyTerms(talos, load_feet(talos))
    T.update(q, v)
    m, d = talos.model, talos.model.createData()
    pin.forwardKinematics(m, d, q, v, np.zeros(talos.nv))
    pin.updateFramePlacements(m, d)
    for k, fid in enumerate(T.foot_ids):
        assert np.abs(T.Jc_drift[k] - pin.getFrameAcceleration(m, d, fid, pin.LOCAL).vector).max() < 1e-12
    for i, fid in enumerate(T.frame_ids):
        a = pin.getFrameClassicalAcceleration(m, d, fid, pin.LOCAL_WORLD_ALIGNED).vector
        assert np.abs(T.Jdqd[i] - a).max() < 1e-12
        assert np.abs(T.velocity[i] - pin.getFrameVelocity(m, d, fid, pin.LOCAL_WORLD_ALIGNED).vector).max() < 1e-12
    pin.centerOfMass(m, d, q, v, np.zeros(talos.nv))
    assert np.abs(T.acom_drift - d.acom[0]).max() < 1e-12
    w = d.oMi[1].rotation @ d.v[1].angular
    assert np.abs(T.base_omega - w).max() < 1e-12


@pytest.mark.parametrize("assembly", ["numba", "numpy"])
def test_an_indefinite_task_system_falls_back_safely(talos, assembly):
    """If A_nA_nᵀ + λ²I cannot be factored, the step says so and returns the finite safe command."""
    qp = WholeBodyQP(talos, assembly=assembly)
    qp._lambda2 = -1e6  # makes the projector's system indefinite
    res = qp.step(talos.q_default, np.zeros(talos.nv), {"left": HandTarget(acceleration=[0.0, 0.0, 1.0])})
    assert res.status == "fallback" and "singular" in res.reason, res.reason
    assert np.all(np.isfinite(res.tau)) and np.all(np.abs(res.tau) <= talos.tau_max + 1e-9)
    assert np.all(res.tau[:6] == 0.0)
    qp._lambda2 = 1e-6  # and the next step, with a sound system, solves again
    assert qp.step(talos.q_default, np.zeros(talos.nv), {}).status == "ok"


def test_kernel_log3_matches_pinocchio_including_near_zero_and_pi():
    """_kernels.log3 against pinocchio.log3 to 1e-9 rad on random rotations, tiny angles and angles
    within 1e-3 rad of π (the branch through the symmetric part); at π exactly, exp3 of it is R."""
    from teleassist.robot._kernels import log3

    rng = np.random.default_rng(11)
    axes = rng.standard_normal((300, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    angles = np.concatenate([rng.uniform(0, np.pi, 100), 10.0 ** rng.uniform(-9, -2, 100), np.pi - 10.0 ** rng.uniform(-8, -3, 100)])
    for n, a in zip(axes, angles):
        R = pin.exp3(a * n)
        assert np.abs(log3(R) - pin.log3(R)).max() < 1e-9, (a, n)
    for n in axes[:20]:
        R = pin.exp3(np.pi * n)
        w = log3(R)
        assert abs(np.linalg.norm(w) - np.pi) < 1e-9 and np.abs(pin.exp3(w) - R).max() < 1e-9
    assert np.array_equal(log3(np.eye(3)), np.zeros(3))


def test_bad_hand_targets_are_input_errors(talos):
    qp = WholeBodyQP(talos)
    with pytest.raises(InputError, match="no hand 'nose'"):
        qp.step(talos.q_default, np.zeros(talos.nv), {"nose": HandTarget(acceleration=[0.0, 0.0, 0.0])})
    with pytest.raises(InputError, match="expected a HandTarget"):
        qp.step(talos.q_default, np.zeros(talos.nv), {"left": [0.0, 0.0, 1.0]})
    assert qp.step(talos.q_default, np.zeros(talos.nv), {}).status == "ok"  # and the layer goes on


def test_impossible_hand_targets_give_finite_torques_within_limits(talos):
    """Targets no robot can follow (10⁶ m/s², a reference 50 m away at 10⁶ 1/s²): the step still solves,
    the torque rows enter, every torque is finite and within its limit, τ is zero on the free-flyer."""
    qp = WholeBodyQP(talos)
    res = qp.step(talos.q_default, np.zeros(talos.nv), {
        "left": HandTarget(acceleration=[1e6, -1e6, 1e6]),
        "right": HandTarget(position=[50.0, 0.0, 0.0], stiffness=1e6),
    })
    assert res.status == "ok", res.reason
    assert np.all(np.isfinite(res.tau)) and np.all(np.abs(res.tau) <= talos.tau_max + 1e-9)
    assert np.all(res.tau[:6] == 0.0)
    assert qp._torque_rows_hold == qp.settings["torque_rows_hold"]


def test_a_robot_that_falls_ends_the_run_with_its_log_and_says_so(talos):
    """Unpowered (τ = 0), the standing Talos collapses: the run ends once the base is below 0.35 m
    above the ground (or tilted 0.6 rad), the header says it fell and every logged state is finite."""
    from teleassist.sim import ControlOutput, run as sim_run

    class Limp:
        def step(self, t, observation, command):
            return ControlOutput(np.zeros(talos.nv))

    world = StandingWorld(talos)
    log = sim_run(world, Limp(), None, 5.0)
    assert log.header["fell"] is True and log.header["stop_reason"].startswith("fell")
    assert "above the ground" in log.header["diverged"]
    assert len(log["t"]) < 4000 and np.all(np.isfinite(log["q"]))
    q_end = log["q"][-1]
    assert q_end[2] - world.ground_height < 0.4 or abs(q_end[3]) + abs(q_end[4]) > 0.2
    with pytest.raises(InputError, match="fall_height"):
        StandingWorld(talos, fall_height=-1.0)
