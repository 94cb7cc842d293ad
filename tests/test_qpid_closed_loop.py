"""QP inverse dynamics in closed loop with the simulator's :class:`teleassist.sim.World` holding the robot
alone (no objects: ``pinocchio.aba``, semi-implicit Euler at 1 kHz)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from dataclasses import dataclass

import pinocchio as pin

from teleassist.robot import HandTarget, QPInverseDynamics, load_robot
from teleassist.sim import World

ROBOTS = ["talos_upper", "baxter"]


@pytest.fixture(scope="module")
def robots():
    return {name: load_robot(name) for name in ROBOTS}


def _start_positions(robot):
    sim = World(robot)
    return sim, {h.name: sim.gripper_placement(h.name).translation.copy() for h in robot.hands}


@dataclass
class ClosedLoopLog:
    """Over the N steps: ``t (N,)`` [s], ``q``, ``v``, ``tau (N, nv)`` [N·m], ``hand_pos (N, H, 3)`` [m]
    (the QP layer's own kinematics, before each step), ``status (N,)``, the distinct fallback ``reasons``."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    hand_pos: np.ndarray
    status: np.ndarray
    reasons: list


def run_closed_loop(qp, targets, duration, sim, hand_forces=None):
    """``qp`` against the world for ``duration`` [s]: ``targets(t, sim)`` the hand targets of each step,
    ``hand_forces(t, sim)`` optional world-frame forces [N] on the hands' controlled points (added to the
    torques as J_pᵀ f: the world has no external-force input of its own)."""
    robot = qp.robot
    n = int(round(duration / sim.control_dt))
    H = len(robot.hands)
    log = ClosedLoopLog(np.zeros(n), np.zeros((n, robot.model.nq)), np.zeros((n, robot.model.nv)),
                        np.zeros((n, robot.model.nv)), np.zeros((n, H, 3)), np.empty(n, dtype=object), [])
    data = robot.model.createData()
    for k in range(n):
        q, v = sim.q[: robot.model.nq].copy(), sim.v[: robot.model.nv].copy()
        res = qp.step(q, v, targets(sim.t, sim))
        log.t[k], log.q[k], log.v[k], log.tau[k] = sim.t, q, v, res.tau
        for i in range(H):
            log.hand_pos[k, i] = qp.terms.placement[i].translation
        log.status[k] = res.status
        if res.status != "ok" and res.reason not in log.reasons:
            log.reasons.append(res.reason)
        tau = np.array(res.tau, dtype=float)
        if hand_forces:
            pin.computeJointJacobians(robot.model, data, q)
            for name, f in hand_forces(sim.t, sim).items():
                J = pin.getFrameJacobian(robot.model, data, robot.hand(name).tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
                tau += J[:3].T @ np.asarray(f, dtype=float)
        sim.step(tau)
    return log


# ---------------------------------------------------------------------------------------------
# tracking


@pytest.mark.parametrize("name", ROBOTS)
def test_both_hands_track_5cm_circles_at_half_a_hertz(robots, name):
    """Circles of radius 5 cm at 0.5 Hz in the frontal (y, z) plane, mirrored for the two hands,
    commanded as feed-forward + impedance (K = 400 /s², D = 40 /s). The hands start at rest on the
    circle: after a 0.5 s transient the tracking error stays below 0.1 mm (measured ~0.03 mm)."""
    robot = robots[name]
    qp = QPInverseDynamics(robot)
    sim, p0 = _start_positions(robot)
    radius, w = 0.05, 2 * np.pi * 0.5

    def reference(t, hand):
        s = 1.0 if hand == "left" else -1.0
        c, sn = np.cos(w * t), np.sin(w * t)
        p = p0[hand] + radius * np.array([0.0, s * (c - 1.0), sn])
        v = radius * w * np.array([0.0, -s * sn, c])
        a = -radius * w * w * np.array([0.0, s * c, sn])
        return p, v, a

    def targets(t, sim):
        out = {}
        for hand in p0:
            p, v, a = reference(t, hand)
            out[hand] = HandTarget(acceleration=a, position=p, velocity=v, stiffness=400.0, damping=40.0)
        return out

    log = run_closed_loop(qp, targets, 2.5, sim)
    assert np.all(log.status == "ok"), log.reasons
    refs = np.array([[reference(t, h.name)[0] for h in robot.hands] for t in log.t])
    err = np.linalg.norm(log.hand_pos - refs, axis=2)
    steady = log.t >= 0.5
    assert err[steady].max() < 1e-4  # [m]
    assert err.max() < 5e-3  # the start transient (the reference starts moving at 0.16 m/s)
    assert np.all(np.abs(log.tau) <= robot.tau_max)


@pytest.mark.parametrize(
    "name, direction, joint_at_limit",
    [
        ("talos_upper", (1.0, 1.0, 0.5), "torso_2_joint"),  # far out to the front-left
        ("baxter", (0.0, -1.0, 0.0), "left_s0"),  # far across the body
    ],
)
def test_target_outside_the_workspace_stops_the_arm_at_its_joint_limits(robots, name, direction, joint_at_limit):
    """A 2 m away target pulls the left hand (K = 100 /s², D = 20 /s) while the right one holds: the
    hand moves towards it, the arm ends at rest (after 4 s) with a joint on its limit, and no joint ever crosses
    a limit (to 1e-6 rad)."""
    robot = robots[name]
    qp = QPInverseDynamics(robot)
    sim, p0 = _start_positions(robot)
    goal = p0["left"] + 2.0 * np.asarray(direction) / np.linalg.norm(direction)

    def targets(t, sim):
        return {
            "left": HandTarget(position=goal, stiffness=100.0, damping=20.0),
            "right": HandTarget(position=p0["right"], stiffness=100.0, damping=20.0),
        }

    log = run_closed_loop(qp, targets, 4.0, sim)
    assert np.all(log.status == "ok"), log.reasons
    distance = np.linalg.norm(log.hand_pos[:, 0] - goal, axis=1)
    assert distance[-1] < distance[0] - 0.3  # moved at least 30 cm towards the goal
    assert np.all(log.q >= robot.q_min - 1e-6) and np.all(log.q <= robot.q_max + 1e-6)
    assert np.abs(log.v[-1]).max() < 0.01  # at rest [rad/s]
    j = robot.model.joints[robot.model.getJointId(joint_at_limit)].idx_q
    assert min(abs(log.q[-1, j] - robot.q_min[j]), abs(log.q[-1, j] - robot.q_max[j])) < 1e-3
    assert np.all(np.abs(log.tau) <= robot.tau_max)


def test_reaching_straight_out_at_the_singularity_ends_at_rest_without_chatter(robots):
    """Baxter's left arm pulled 2 m straight ahead ends stretched out (σ_min of its Jacobian ~ 0.007):
    the damped least squares near the singularity let it come to rest, with torques that do not
    chatter from one step to the next."""
    robot = robots["baxter"]
    qp = QPInverseDynamics(robot)
    sim, p0 = _start_positions(robot)
    goal = p0["left"] + np.array([2.0, 0.0, 0.0])
    targets = {
        "left": HandTarget(position=goal, stiffness=100.0, damping=20.0),
        "right": HandTarget(position=p0["right"], stiffness=100.0, damping=20.0),
    }
    log = run_closed_loop(qp, lambda t, s: targets, 4.0, sim)
    assert np.all(log.status == "ok"), log.reasons
    assert np.abs(log.v[-1]).max() < 0.01  # [rad/s]
    assert np.abs(np.diff(log.tau[-500:], axis=0)).max() < 0.5  # [N·m per step]
    assert np.all(log.q >= robot.q_min - 1e-6) and np.all(log.q <= robot.q_max + 1e-6)


# ---------------------------------------------------------------------------------------------
# full-matrix stiffness

_R = Rotation.from_euler("xyz", [0.3, -0.4, 0.7]).as_matrix()
_K_FORCE = _R @ np.diag([2000.0, 200.0, 800.0]) @ _R.T  # N/m: stiff along _R[:,0], compliant along _R[:,1]


def _spring_run(robot, force, duration=3.0, offset=np.zeros(3)):
    """Both hands hold their start position with stiffness _K_FORCE [N/m] (force impedance); the
    left one is pushed by ``force`` [N] (world) and starts ``offset`` [m] away from its reference."""
    qp = QPInverseDynamics(robot)
    sim, p0 = _start_positions(robot)
    ref = {h: p0[h] + (offset if h == "left" else 0.0) for h in p0}
    w, V = np.linalg.eigh(_K_FORCE)
    D = V @ np.diag(2.0 * np.sqrt(2.0 * w)) @ V.T  # N·s/m, about critical for a 2 kg hand
    targets = {h: HandTarget(position=ref[h], stiffness=_K_FORCE, damping=D, impedance="force") for h in ref}
    log = run_closed_loop(qp, lambda t, s: targets, duration, sim, hand_forces=lambda t, s: {"left": force})
    assert np.all(log.status == "ok"), log.reasons
    return log, ref["left"]


@pytest.mark.parametrize("axis, k", [(0, 2000.0), (1, 200.0)])
def test_force_along_a_principal_direction_gives_the_matching_stiffness(robots, axis, k):
    """A 5 N push along the stiff (2000 N/m) or compliant (200 N/m) direction: the steady displacement
    is parallel to the push and |F|/|Δx| matches the stiffness within 1 %."""
    force = 5.0 * _R[:, axis]
    log, ref = _spring_run(robots["talos_upper"], force)
    disp = log.hand_pos[-1, 0] - ref
    assert np.linalg.norm(force) / np.linalg.norm(disp) == pytest.approx(k, rel=0.01)
    assert np.dot(disp, force) / (np.linalg.norm(disp) * np.linalg.norm(force)) > 0.999
    assert np.abs(log.v[-1]).max() < 1e-3  # settled


def test_the_hand_yields_ten_times_more_along_the_compliant_direction(robots):
    stiff, _ = _spring_run(robots["talos_upper"], 5.0 * _R[:, 0], duration=2.0)
    compliant, ref = _spring_run(robots["talos_upper"], 5.0 * _R[:, 1], duration=2.0)
    ratio = np.linalg.norm(compliant.hand_pos[-1, 0] - ref) / np.linalg.norm(stiff.hand_pos[-1, 0] - ref)
    assert ratio == pytest.approx(10.0, rel=0.02)


def test_an_oblique_force_is_resisted_by_the_full_matrix(robots):
    """For a force not along a principal direction, K Δx = F (the displacement is not parallel to
    F: the off-diagonal terms act) to 1 % of |F|."""
    force = np.array([3.0, -2.0, 4.0])
    log, ref = _spring_run(robots["baxter"], force)
    disp = log.hand_pos[-1, 0] - ref
    assert np.linalg.norm(_K_FORCE @ disp - force) < 0.01 * np.linalg.norm(force)
    assert np.dot(disp, force) / (np.linalg.norm(disp) * np.linalg.norm(force)) < 0.95  # not parallel


def test_a_hand_displaced_along_the_stiff_direction_returns(robots):
    log, ref = _spring_run(robots["talos_upper"], np.zeros(3), duration=1.0, offset=0.02 * _R[:, 0])
    err = np.linalg.norm(log.hand_pos[:, 0] - ref, axis=1)
    assert err[0] == pytest.approx(0.02, abs=1e-9)
    assert err[-1] < 5e-4  # returned to within 0.5 mm (2.5 % of the displacement) after 1 s


def test_acceleration_impedance_follows_the_coupled_linear_error_dynamics(robots):
    """In acceleration units the hand error e = p − p_ref obeys ë = −K e − D ė with full K [1/s²],
    D [1/s]: the simulated error matches expm([[0, I], [−K, −D]] t) e₀ within 2 % of |e₀|."""
    robot = robots["baxter"]
    K = np.array([[150.0, 60.0, 0.0], [60.0, 100.0, -30.0], [0.0, -30.0, 200.0]])
    D = 2.0 * np.real(np.linalg.eigvalsh(K).max()) ** 0.5 * np.eye(3) * 0.6
    qp = QPInverseDynamics(robot)
    sim, p0 = _start_positions(robot)
    e0 = np.array([0.01, -0.005, 0.008])
    ref = {"left": p0["left"] - e0, "right": p0["right"]}
    targets = {h: HandTarget(position=ref[h], stiffness=K, damping=D) for h in ref}
    log = run_closed_loop(qp, lambda t, s: targets, 0.6, sim)
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-K, -D]])
    for k in (50, 100, 200, 400, 599):
        expected = (expm(A * log.t[k]) @ np.concatenate([e0, np.zeros(3)]))[:3]
        measured = log.hand_pos[k, 0] - ref["left"]
        assert np.linalg.norm(measured - expected) < 0.02 * np.linalg.norm(e0), k
