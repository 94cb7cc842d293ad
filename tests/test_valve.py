"""The valve: stiction, Coulomb and viscous friction, and a robot turning it through a grasp."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.minjerk import minimum_jerk
from teleassist.robot import load_robot
from teleassist.sim import Valve, World, run
from teleassist.sim.controllers import GravityCompensation, HandImpedanceController

I, B, F_DYN, F_STAT = 0.08, 0.5, 1.0, 1.5  # kg·m², N·m·s/rad, N·m, N·m


@pytest.fixture(scope="module")
def right_hand(talos):
    return World(talos).observe().hand_pos[1].copy()


def valve_at(point) -> Valve:
    return Valve.with_handle_at(point, inertia=I, damping=B, friction_dynamic=F_DYN, friction_static=F_STAT)


def spin(talos, valve: Valve, torque: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Angle and velocity of a free valve under a constant torque [N·m] about its axis."""
    world = World(talos, [valve])
    hold = GravityCompensation(talos)
    angle, velocity = [], []
    for _ in range(int(round(duration / world.control_dt))):
        obs = world.observe()
        world.step(hold.step(obs.t, obs, None).tau, object_tau={"valve": [torque]})
        st = world.observe().objects["valve"]
        angle.append(st.angle)
        velocity.append(st.velocity)
    return np.array(angle), np.array(velocity)


@pytest.mark.parametrize("torque", [0.5, 1.2, 1.49, -1.49])
def test_torque_below_static_friction_does_not_move_the_valve(talos, right_hand, torque):
    angle, velocity = spin(talos, valve_at(right_hand), torque, 1.0)
    assert np.all(angle == 0.0) and np.all(velocity == 0.0)


def test_torque_above_static_friction_accelerates_as_coulomb_plus_viscous_friction_says(talos, right_hand):
    torque, duration = 2.0, 1.0
    angle, velocity = spin(talos, valve_at(right_hand), torque, duration)
    t = np.arange(1, len(velocity) + 1) * 1e-3
    # I dω/dt = τ − F_dyn − B ω from rest: ω = (τ − F_dyn)/B (1 − exp(−B t / I))
    omega = (torque - F_DYN) / B * (1.0 - np.exp(-B * t / I))
    theta = (torque - F_DYN) / B * (t - I / B * (1.0 - np.exp(-B * t / I)))
    assert np.max(np.abs(velocity - omega)) < 0.01 * omega[-1]  # 1 % of the final speed
    assert abs(angle[-1] - theta[-1]) < 0.01 * theta[-1]


def test_a_moving_valve_left_alone_stops_and_stays_stopped(talos, right_hand):
    world = World(talos, [valve_at(right_hand)])
    hold = GravityCompensation(talos)
    for k in range(1500):
        obs = world.observe()
        world.step(hold.step(obs.t, obs, None).tau, object_tau={"valve": [3.0 if k < 300 else 0.0]})
    st = world.observe().objects["valve"]
    assert st.velocity == 0.0 and st.angle > 0.5


def test_robot_turning_the_grasped_valve_logs_torque_equal_to_tangential_force_times_radius(talos, right_hand):
    valve = valve_at(right_hand)
    world = World(talos, [valve])
    assert world.grasp("right", "valve")
    turn, duration = 0.8, 1.5

    def targets(t, obs):
        phi, dphi = (x[0, 0] for x in minimum_jerk(np.zeros(1), np.full(1, turn), duration, np.array([t])))
        p = valve.handle_point(phi)
        return {"right": (p, (valve.handle_point(phi + 1e-6) - p) / 1e-6 * dphi)}

    ctrl = HandImpedanceController(talos, stiffness=1500.0, damping=80.0, targets=targets)
    log = run(world, ctrl, None, 2.0)
    assert log["valve_angle"][-1] > 0.7  # rad

    axis, centre = valve.pose.rotation[:, 2], valve.pose.translation
    f_valve = -log["constraint_force"][:, 1]  # the hand's force on the valve (N)
    lever = log["hand_pos"][:, 1] - centre
    lever -= np.outer(lever @ axis, axis)  # in the wheel's plane: length = radius
    assert np.allclose(np.linalg.norm(lever, axis=1), valve.radius, atol=1e-3)
    tangent = np.cross(axis, lever / np.linalg.norm(lever, axis=1, keepdims=True))
    torque = valve.radius * np.einsum("ij,ij->i", f_valve, tangent)  # tangential force × radius

    # the constraint force at step k drives the step k -> k+1 (logged at row k+1)
    omega = log["valve_velocity"]
    alpha = np.diff(omega) / 1e-3
    tau_k = torque[1:]
    moving = np.abs(omega[1:]) > 0.05
    assert moving.sum() > 500
    expected = I * alpha[moving] + B * omega[:-1][moving] + F_DYN * np.sign(omega[:-1][moving])
    assert np.max(np.abs(tau_k[moving] - expected)) < 0.02 * F_STAT  # N·m
    # while at rest before breaking free, the torque stays within the static friction
    at_rest = np.flatnonzero(omega == 0.0)
    first_motion = np.flatnonzero(omega != 0.0)[0]
    assert np.all(np.abs(torque[at_rest[at_rest < first_motion]]) <= F_STAT + 1e-6)
