"""teleassist.sim.world: physics of the robot-and-objects model, grasps, determinism, logs."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import InputError
from teleassist.minjerk import minimum_jerk
from teleassist.robot import load_robot
from teleassist.sim import BimanualBox, ControlOutput, Log, ScriptedOperator, Valve, Waypoint, World, object_from_spec, run
from teleassist.sim.controllers import GravityCompensation, HandImpedanceController


@pytest.fixture(scope="module")
def hands_at_rest(talos):
    """Gripper points [m, world] at the default posture, left then right."""
    return World(talos).observe().hand_pos.copy()


def passive_energies(robot, control_dt: float, duration: float = 2.0, joint_damping: float = 0.0, joint_friction: float = 0.0):
    # no end stops: these tests are about the integrator's energy, and a stop is an inelastic impact
    world = World(robot, control_dt=control_dt, joint_damping=joint_damping, joint_friction=joint_friction, joint_stops=False)
    E = [world.energy()]
    kinetic = [0.0]
    for _ in range(int(round(duration / control_dt))):
        world.step(np.zeros(robot.nv))
        E.append(world.energy())
        kinetic.append(pin.computeKineticEnergy(world.model, world.data, world.q, world.v))
    return np.array(E), np.array(kinetic)


def same_spec(a: dict, b: dict) -> bool:
    """Equal specs, poses to 1e-12 (a quaternion's last digit may change through SE3)."""
    pa, pb = a["pose"], b["pose"]
    rest_a = {k: v for k, v in a.items() if k != "pose"}
    rest_b = {k: v for k, v in b.items() if k != "pose"}
    return (
        rest_a == rest_b
        and np.allclose(pa["position"], pb["position"], atol=1e-12)
        and np.allclose(pa["quaternion"], pb["quaternion"], atol=1e-12)
    )


# ---------------------------------------------------------------------------------------------------------
# energy


def test_passive_robot_without_damping_keeps_its_energy_within_3_percent_of_peak_kinetic_over_2s(talos):
    E, kinetic = passive_energies(talos, 1e-3)
    assert kinetic.max() > 50.0  # the arms really fall and swing (J)
    drift = np.abs(E - E[0]).max()
    assert drift < 0.03 * kinetic.max()


def test_energy_drift_of_semi_implicit_euler_shrinks_with_the_step(talos):
    E1, _ = passive_energies(talos, 1e-3, duration=1.0)
    E2, _ = passive_energies(talos, 5e-4, duration=1.0)
    # first order: halving the step at least nearly halves the drift
    assert np.abs(E2 - E2[0]).max() < 0.6 * np.abs(E1 - E1[0]).max()


@pytest.mark.parametrize("damping, friction", [(1.0, 0.0), (0.0, 2.0)])
def test_passive_robot_with_joint_damping_or_friction_loses_energy_monotonically(talos, damping, friction):
    E, _ = passive_energies(talos, 1e-3, joint_damping=damping, joint_friction=friction)
    assert np.all(np.diff(E) <= 1e-9)
    assert E[-1] < E[0] - 10.0  # it really dissipates (J)


# ---------------------------------------------------------------------------------------------------------
# input checks


def test_nan_torque_raises_and_does_not_move_the_world(talos):
    world = World(talos)
    q_before = world.q.copy()
    tau = np.zeros(talos.nv)
    tau[3] = np.nan
    with pytest.raises(InputError, match="tau"):
        world.step(tau)
    with pytest.raises(InputError, match="tau"):
        world.step(np.full(talos.nv, np.inf))
    with pytest.raises(InputError, match="tau"):
        world.step(np.zeros(talos.nv + 1))
    assert np.array_equal(world.q, q_before) and world.t == 0.0


def test_bad_settings_are_rejected_naming_the_argument(talos):
    with pytest.raises(InputError, match="control_dt"):
        World(talos, control_dt=0.0)
    with pytest.raises(InputError, match="joint_damping"):
        World(talos, joint_damping=-1.0)
    with pytest.raises(InputError, match="baumgarte"):
        World(talos, baumgarte=(1.0,))
    with pytest.raises(InputError, match="names must be unique"):
        World(talos, [Valve(pin.SE3.Identity()), Valve(pin.SE3.Identity())])


def test_world_model_keeps_the_robot_as_leading_slices(talos, hands_at_rest):
    valve = Valve.with_handle_at(hands_at_rest[1])
    box = BimanualBox(pin.SE3(np.eye(3), np.array([0.6, 0.0, -0.2])))
    world = World(talos, [valve, box])
    assert world.nq == talos.nq + 1 + 7 and world.nv == talos.nv + 1 + 6
    assert np.array_equal(world.q[: talos.nq], talos.q_default)
    qs, vs = world.object_slices("box")
    assert (qs.start, vs.start) == (talos.nq + 1, talos.nv + 1)
    assert set(world.handle_names) == {"valve/handle", "box/left", "box/right"}


def test_object_specs_round_trip(hands_at_rest):
    valve = Valve.with_handle_at(hands_at_rest[1], friction_static=2.0, damping=0.3)
    box = BimanualBox(pin.SE3(pin.utils.rotate("z", 0.3), np.array([0.6, 0.0, -0.2])), size=(0.2, 0.5, 0.1))
    for obj in (valve, box):
        again = object_from_spec(obj.spec())
        assert same_spec(again.spec(), obj.spec())
    with pytest.raises(InputError, match="kind"):
        object_from_spec({"kind": "lamp"})
    with pytest.raises(InputError, match="unknown field"):
        object_from_spec({**valve.spec(), "colour": "red"})
    with pytest.raises(InputError, match="friction_static"):
        Valve(pin.SE3.Identity(), friction_static=0.5, friction_dynamic=1.0)


def test_objects_bring_geometry_for_the_replay(talos, hands_at_rest):
    world = World(talos, [Valve.with_handle_at(hands_at_rest[1]), BimanualBox(pin.SE3(np.eye(3), np.array([0.6, 0, -0.2])))])
    names = [g.name for g in world.geometry_model.geometryObjects]
    assert "valve/handle" in names and "box/box" in names
    for g in world.geometry_model.geometryObjects:
        assert 0 <= g.parentJoint < world.model.njoints


# ---------------------------------------------------------------------------------------------------------
# grasps


def turn_targets(valve: Valve, angle: float, duration: float, hand: str = "right"):
    """Reference of the gripper point along the rim: minimum-jerk turn by ``angle`` [rad]."""

    def targets(t, obs):
        phi, dphi = (x[0, 0] for x in minimum_jerk(np.zeros(1), np.full(1, angle), duration, np.array([t])))
        p = valve.handle_point(phi)
        dp = (valve.handle_point(phi + 1e-6) - p) / 1e-6 * dphi
        return {hand: (p, dp)}

    return targets


def test_grasp_is_refused_when_the_hand_is_far_or_fast(talos, hands_at_rest):
    valve = Valve.with_handle_at(hands_at_rest[1] + np.array([0.0, 0.0, 0.1]))
    world = World(talos, [valve], grasp_distance=0.03)
    assert not world.grasp("right", "valve")
    assert "grasp_distance" in world.last_grasp_refusal
    near = World(talos, [Valve.with_handle_at(hands_at_rest[1])], grasp_speed=0.05)
    near.reset(v=np.full(talos.nv, 0.5))
    assert not near.grasp("right", "valve/handle")
    assert "grasp_speed" in near.last_grasp_refusal
    near.reset()
    assert near.grasp("right", "valve/handle") and near.grasps == {"right": "valve/handle"}
    assert not near.grasp("left", "valve/handle")  # already held
    with pytest.raises(InputError, match="hand"):
        near.grasp("third", "valve")


def test_grasp_holds_the_hand_on_the_handle_within_half_a_millimetre_while_the_arm_turns_it(talos, hands_at_rest):
    valve = Valve.with_handle_at(hands_at_rest[1])
    world = World(talos, [valve])
    assert world.grasp("right", "valve")
    ctrl = HandImpedanceController(talos, stiffness=1500.0, damping=80.0, targets=turn_targets(valve, 0.8, 1.5))
    log = run(world, ctrl, None, 2.0)
    assert log["valve_angle"][-1] > 0.6  # the arm did turn it (rad)
    assert np.nanmax(log["grasp_error"][:, 1]) < 5e-4  # m


def test_baumgarte_correction_removes_the_drift_of_the_grasp(talos, hands_at_rest):
    valve = Valve.with_handle_at(hands_at_rest[1])
    final = {}
    for gains in ((0.0, 0.0), (400.0, 40.0)):
        world = World(talos, [valve], baumgarte=gains)
        assert world.grasp("right", "valve")
        ctrl = HandImpedanceController(talos, stiffness=1500.0, damping=80.0, targets=turn_targets(valve, 0.8, 1.0))
        final[gains] = run(world, ctrl, None, 1.2)["grasp_error"][-1, 1]
    assert final[(0.0, 0.0)] > 1e-5  # uncorrected: drifts (m)
    assert final[(400.0, 40.0)] < 1e-2 * final[(0.0, 0.0)]  # corrected: a hundred times less


def test_release_lets_hand_and_handle_separate(talos, hands_at_rest):
    valve = Valve.with_handle_at(hands_at_rest[1])
    world = World(talos, [valve])
    assert world.grasp("right", "valve")
    away = hands_at_rest[1] + np.array([-0.1, 0.0, 0.0])
    ctrl = HandImpedanceController(talos, targets=lambda t, obs: {"right": (away, np.zeros(3))})
    run(world, ctrl, None, 0.3)
    held = np.linalg.norm(world.observe().hand_pos[1] - world.handle_placement("valve/handle").translation)
    assert held < 1e-3  # still held: the hand pulls but cannot leave (m)
    assert world.release("right") and world.grasps == {}
    log = run(world, ctrl, None, 0.7)
    handle = world.handle_placement("valve/handle").translation
    assert np.linalg.norm(log["hand_pos"][-1, 1] - handle) > 0.05
    assert np.all(np.isnan(log["grasp_error"][:, 1])) and not log["grasped"][:, 1].any()
    assert np.allclose(log["constraint_force"][:, 1], 0.0)


def test_wrist_force_of_a_pushing_hand_is_the_reaction_in_world_frame(talos, hands_at_rest):
    # gravity compensated arm pushing down 3 N on a handle at the bottom of the wheel (radial: no turn)
    valve = Valve.with_handle_at(hands_at_rest[1])
    world = World(talos, [valve])
    assert world.grasp("right", "valve")
    push = np.array([0.0, 0.0, -3.0])
    ctrl = HandImpedanceController(talos, stiffness=0.0, damping=0.0, posture_stiffness=0.0)
    model, data = talos.model, talos.model.createData()
    fid = talos.hands[1].tool_frame_id

    class Push:
        def step(self, t, obs, cmd):
            out = ctrl.step(t, obs, cmd)
            pin.computeJointJacobians(model, data, obs.q)
            J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
            return ControlOutput(out.tau + J.T @ push)

    log = run(world, Push(), None, 0.3)
    assert np.allclose(log["constraint_force"][-1, 1], -push, atol=1e-3)  # N
    assert abs(log["valve_angle"][-1]) < 1e-9


# ---------------------------------------------------------------------------------------------------------
# the bimanual box


@pytest.fixture(scope="module")
def box_between_hands(hands_at_rest):
    centre = 0.5 * (hands_at_rest[0] + hands_at_rest[1])
    width = 2.0 * (hands_at_rest[0][1] - centre[1]) - 2 * 0.04
    return BimanualBox(pin.SE3(np.eye(3), centre), size=(0.2, width, 0.15), mass=2.0, handle_offset=0.04)


def test_box_rests_on_its_support_until_both_hands_hold_it_then_is_carried(talos, hands_at_rest, box_between_hands):
    world = World(talos, [box_between_hands])
    lift = np.array([0.0, 0.0, 0.1])

    def targets(t, obs):
        s, ds = (x[0, 0] for x in minimum_jerk(np.zeros(1), np.ones(1), 1.0, np.array([t])))
        return {h: (hands_at_rest[i] + s * lift, ds * lift) for i, h in enumerate(("left", "right"))}

    ctrl = HandImpedanceController(talos, stiffness=2000.0, damping=100.0, targets=targets)
    assert world.grasp("left", "box/left")
    assert world.observe().objects["box"].supported  # one hand: still on the support
    assert world.grasp("right", "box/right")
    assert not world.observe().objects["box"].supported
    log = run(world, ctrl, None, 1.5)
    rise = log["box_position"][-1] - box_between_hands.pose.translation
    assert abs(rise[2] - 0.1) < 0.02  # carried up with the hands (m)
    assert np.nanmax(log["grasp_error"]) < 1e-3
    # the hands together carry the box's weight (N)
    assert abs(log["constraint_force"][-1, :, 2].sum() + 2.0 * 9.81) < 1.0


def test_box_released_in_the_air_falls_and_put_back_is_supported_again(talos, hands_at_rest, box_between_hands):
    world = World(talos, [box_between_hands])
    world.grasp("left", "box/left")
    world.grasp("right", "box/right")
    hold = HandImpedanceController(talos, stiffness=2000.0, damping=100.0, targets=lambda t, o: {"left": (hands_at_rest[0], np.zeros(3)), "right": (hands_at_rest[1], np.zeros(3))})
    run(world, hold, None, 0.2)
    world.release("left")
    world.release("right")
    assert world.observe().objects["box"].supported  # still at its resting pose: back on the support
    lifted = World(talos, [box_between_hands])
    lifted.grasp("left", "box/left")
    lifted.grasp("right", "box/right")
    up = HandImpedanceController(talos, stiffness=2000.0, damping=100.0, targets=lambda t, o: {"left": (hands_at_rest[0] + [0, 0, 0.1], np.zeros(3)), "right": (hands_at_rest[1] + [0, 0, 0.1], np.zeros(3))})
    run(lifted, up, None, 1.0)
    lifted.release("left")
    lifted.release("right")
    z0 = lifted.observe().objects["box"].position[2]
    log = run(lifted, up, None, 0.2)
    assert not log["box_supported"].any()
    drop = z0 - log["box_position"][-1, 2]
    assert abs(drop - 0.5 * 9.81 * 0.2**2) < 0.01  # free fall (m)


# ---------------------------------------------------------------------------------------------------------
# determinism and logs


def noisy_run(robot, hands, seed: int) -> Log:
    valve = Valve.with_handle_at(hands[1])
    world = World(robot, [valve], joint_damping=0.5)
    op = ScriptedOperator(
        {"right": [Waypoint(hands[1] + [0.0, 0.02, 0.0], 0.3, grasp=True), Waypoint(hands[1] + [0.0, 0.05, 0.05], 0.4)]},
        rng=np.random.default_rng(seed),
        noise=0.002,
        tremor=0.001,
        latency=0.02,
        dropouts=[(0.4, 0.5)],
    )
    ctrl = HandImpedanceController(robot, stiffness=800.0, damping=60.0)
    return run(world, ctrl, op, 0.8, seed=seed)


def test_same_seed_gives_a_bit_identical_log_and_another_seed_does_not(talos, hands_at_rest):
    a = noisy_run(talos, hands_at_rest, 7)
    b = noisy_run(talos, hands_at_rest, 7)
    c = noisy_run(talos, hands_at_rest, 8)
    assert a.equal(b)
    assert not a.equal(c)


def test_log_saves_and_loads_every_array_and_the_header(tmp_path, talos, hands_at_rest):
    log = noisy_run(talos, hands_at_rest, 3)
    path = log.save(tmp_path / "run")
    assert path.suffix == ".npz"
    again = Log.load(path)
    assert again.equal(log, ignore_header=())
    h = again.header
    assert h["robot"]["name"] == "talos_upper" and h["seed"] == 3 and h["control_dt"] == 1e-3
    assert set(h["versions"]) >= {"teleassist", "pinocchio", "numpy"}
    assert same_spec(object_from_spec(h["objects"][0]).spec(), h["objects"][0])
    n = len(log)
    assert log["hand_pos"].shape == (n, 2, 3) and log["hand_rot"].shape == (n, 2, 3, 3)
    assert log["cmd_cov"].shape == (n, 2, 3, 3) and log["valve_angle"].shape == (n,)


def test_log_rejects_ragged_arrays_and_missing_files(tmp_path):
    with pytest.raises(InputError, match="first axis"):
        Log.from_arrays(t=np.zeros(3), q=np.zeros((2, 4)))
    with pytest.raises(InputError, match="JSON"):
        Log.from_arrays({"t": np.zeros(2)}, header={"bad": object()})
    with pytest.raises(InputError, match="no such log"):
        Log.load(tmp_path / "absent.npz")


def test_run_stops_early_with_the_reason_in_the_header(talos):
    world = World(talos)
    log = run(world, GravityCompensation(talos), None, 1.0, stop=lambda obs: "time is up" if obs.t >= 0.25 else None)
    assert log.header["stop_reason"] == "time is up"
    assert abs(log["t"][-1] - 0.25) < 1e-9 and len(log) == 251


def test_controller_internals_are_logged_with_nan_where_absent(talos):
    class Ctrl:
        def __init__(self):
            self.g = GravityCompensation(talos)

        def step(self, t, obs, cmd):
            out = self.g.step(t, obs, cmd)
            if t >= 0.05:
                out.internals["authority"] = np.array(0.5)
                out.internals["stiffness"] = np.eye(3)[None].repeat(2, axis=0)
            return out

    log = run(World(talos), Ctrl(), None, 0.1)
    assert log["authority"].shape == (100,) and log["stiffness"].shape == (100, 2, 3, 3)
    assert np.all(np.isnan(log["authority"][:50])) and np.all(log["authority"][50:] == 0.5)


def test_progress_bar_goes_to_stderr_only_when_asked(talos, capsys):
    run(World(talos), GravityCompensation(talos), None, 0.05, progress=True)
    err = capsys.readouterr().err
    assert "0.05/0.05 s sim" in err and "real time" in err
    run(World(talos), GravityCompensation(talos), None, 0.05)  # not a terminal: off by default
    assert capsys.readouterr().err == ""


def test_a_baxter_world_steps_and_grasps_too():
    baxter = load_robot("baxter")
    world = World(baxter, [Valve.with_handle_at(World(baxter).observe().hand_pos[0], name="wheel")])
    assert world.grasp("left", "wheel")
    log = run(world, GravityCompensation(baxter), None, 0.2)
    assert np.nanmax(log["grasp_error"][:, 0]) < 1e-3 and np.isfinite(log["q"]).all()


def test_world_with_objects_has_the_robot_model_dynamics(talos, hands_at_rest):
    """The world's free dynamics of the robot equal pinocchio.aba on the robot's own model
    (appendModel must not lose the armature, friction or damping of the robot's joints)."""
    valve = Valve(pin.SE3(np.eye(3), np.array([0.5, -0.2, 0.0])), radius=0.1)
    world = World(talos, [valve])
    np.testing.assert_array_equal(world.model.armature[: talos.model.nv], talos.model.armature)
    rng = np.random.default_rng(0)
    q = talos.q_default + 0.05 * rng.standard_normal(talos.model.nq)
    v = 0.3 * rng.standard_normal(talos.model.nv)
    tau = 2.0 * rng.standard_normal(talos.model.nv)
    world.reset(q, v)
    world.step(tau)
    expected = pin.aba(talos.model, talos.model.createData(), q, v, tau)
    achieved = (world.observe().v - v) / world.control_dt
    np.testing.assert_allclose(achieved, expected, rtol=1e-9, atol=1e-9)


# issue 17, class 4: joint stops, as a real robot's mechanical end stops


@pytest.mark.parametrize("stops", [True, False])
def test_a_joint_pushed_into_its_limit_rests_on_the_end_stop(talos, stops):
    iq = talos.joint_names.index("arm_right_4_joint")
    q0 = talos.q_default.copy()
    q0[iq] = talos.q_max[iq] - 0.02
    world = World(talos, q0=q0, joint_stops=stops)
    qs = []
    for _ in range(300):  # 0.3 s of gravity compensation plus 5 N·m into the upper limit
        tau = pin.computeGeneralizedGravity(talos.model, talos.model.createData(), world.q[: talos.nq])
        tau[iq] += 5.0
        world.step(np.clip(tau, -talos.tau_max, talos.tau_max))
        qs.append(world.q[iq])
    qs = np.array(qs)
    if stops:
        assert qs.max() <= talos.q_max[iq] + 1e-12  # never past the stop
        assert qs[-1] == pytest.approx(talos.q_max[iq], abs=1e-9) and world.v[iq] == pytest.approx(0.0, abs=1e-9)
        assert world.stop_ticks["arm_right_4_joint"] > 200  # resting on it
        assert set(world.stop_ticks) == {"arm_right_4_joint"}
    else:  # without stops the joint goes through its limit: what the issue saw
        assert qs[-1] > talos.q_max[iq] + 0.1 and world.stop_ticks == {}


def test_a_run_whose_simulation_diverges_keeps_its_log_and_says_so(talos):
    """The world's state leaves the finite numbers at step 100 (its own check raises
    SimulationDiverged, as when a robot falls apart): the run ends at that tick with the 101 ticks
    before it logged, the header names the divergence, nothing is raised and nothing is lost."""
    from teleassist.sim import SimulationDiverged

    class Fragile(World):
        def step(self, tau, object_tau=None):
            if self.step_count == 100:
                raise SimulationDiverged(f"state became non-finite at t = {self.t:.4f} s (step {self.step_count})")
            super().step(tau, object_tau)

    world = Fragile(talos)
    log = run(world, GravityCompensation(talos), None, 0.5)
    assert len(log["t"]) == 101 and abs(log["t"][-1] - 0.1) < 1e-9
    assert "non-finite" in log.header["diverged"] and log.header["stop_reason"].startswith("diverged")
    assert np.all(np.isfinite(log["q"]))
    assert run(World(talos), GravityCompensation(talos), None, 0.05).header["diverged"] is None


# ---------------------------------------------------------------------------------------------------------
# the step's shortcuts are the same numbers


def test_the_valve_friction_probe_on_the_kept_factorisation_is_bit_identical_to_a_full_solve(talos, hands_at_rest):
    """A held valve at rest costs a second dynamics solve per step (the friction probe, τ + e_valve):
    World re-solves only the last stage of constraintDynamics on its factorisation. Its
    acceleration and constraint forces are those of the full call, bit for bit (a = x[nc:],
    λ = −x[:nc]), the factorisation being the one of the same (q, v, constraints)."""
    valve = Valve.with_handle_at(hands_at_rest[1])
    world = World(talos, [valve], joint_damping=0.1)
    assert world.grasp("right", "valve")
    ctrl = GravityCompensation(talos)
    rng = np.random.default_rng(3)
    iv = world.object_slices("valve")[1].start
    for k in range(60):
        obs = world.observe()
        tau = np.asarray(ctrl.step(obs.t, obs, None).tau) + rng.normal(scale=2.0, size=talos.nv)
        tau_full = np.zeros(world.nv)
        tau_full[: talos.nv] = tau
        a, lam = world._solve(tau_full)
        probe = tau_full.copy()
        probe[iv] += 1.0
        a_fast, lam_fast = world._solve(probe, again=True)
        a_full, lam_full = world._solve(probe)
        assert a_fast.tobytes() == a_full.tobytes() and lam_fast.tobytes() == lam_full.tobytes()
        assert lam.shape == (3,) and not np.array_equal(a_fast, a)  # a real constrained probe
        world.step(tau)


def test_an_observation_carries_every_field_of_its_dataclass(talos, hands_at_rest):
    """observe() fills the frozen dataclasses without their __init__ (half the cost): every field
    is there and the objects equal the ones __init__ builds."""
    from teleassist.sim.world import ObjectState, Observation

    world = World(talos, [Valve.with_handle_at(hands_at_rest[1]), BimanualBox(pin.SE3(np.eye(3), np.array([0.6, 0.0, -0.2])))])
    obs = world.observe()
    assert list(vars(obs)) == list(Observation.__dataclass_fields__)
    again = Observation(**vars(obs))
    assert again.t == obs.t and again.objects == obs.objects and again.grasped == obs.grasped
    assert list(obs.objects) == ["valve", "box"]
    for state in obs.objects.values():
        assert list(vars(state)) == list(ObjectState.__dataclass_fields__)
    assert obs.objects["valve"] == ObjectState("valve", angle=0.0, velocity=0.0)
