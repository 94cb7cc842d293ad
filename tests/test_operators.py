"""teleassist.sim.operators: scripted, recorded and network operators."""

from __future__ import annotations

import dataclasses
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from teleassist.errors import InputError, NotPositiveDefiniteError
from teleassist.robot import load_robot
from teleassist.sim import HandCommand, OperatorCommand, RecordedOperator, ScriptedOperator, UDPOperator, Waypoint, World, run
from teleassist.sim.controllers import HandImpedanceController

REPO = Path(__file__).resolve().parents[1]
CLIENT = REPO / "examples" / "udp_operator_client.py"
START = np.array([0.4, -0.3, -0.1])
GOAL_A = START + np.array([0.05, 0.0, 0.05])
GOAL_B = START + np.array([0.0, 0.08, 0.0])


def script(**kw) -> ScriptedOperator:
    intent = {"right": [Waypoint(GOAL_A, 0.5, hold=0.2, grasp=True), Waypoint(GOAL_B, 0.5, grasp=False)]}
    return ScriptedOperator(intent, start={"right": START}, **kw)


def commands(op, times) -> list:
    return [op.command(float(t), None) for t in times]


# ---------------------------------------------------------------------------------------------------------
# scripted


def test_scripted_operator_reaches_each_goal_of_its_intent_open_loop_at_rest():
    op = script()
    times = np.arange(0, 1.5, 1e-3)
    cmds = commands(op, times)
    pos = np.array([c.hands["right"].position for c in cmds])
    vel = np.array([c.hands["right"].velocity for c in cmds])
    k_a, k_b = 500, 1200  # reached at 0.5 s, held 0.2 s, reached B at 1.2 s
    assert np.allclose(pos[k_a], GOAL_A, atol=1e-12) and np.allclose(vel[k_a], 0.0, atol=1e-12)
    assert np.allclose(pos[k_a:700], GOAL_A, atol=1e-12)
    assert np.allclose(pos[k_b:], GOAL_B, atol=1e-12) and np.allclose(vel[k_b:], 0.0, atol=1e-12)
    # minimum jerk: half way at mid-segment, peak speed 1.875 × mean speed
    assert np.allclose(pos[250], 0.5 * (START + GOAL_A), atol=1e-12)
    assert abs(np.linalg.norm(vel[250]) - 1.875 * np.linalg.norm(GOAL_A - START) / 0.5) < 1e-9
    # grasp requests as the waypoints are reached
    grasp = [c.hands["right"].grasp for c in cmds]
    assert grasp[499] is None and grasp[500] is True and grasp[1199] is True and grasp[1200] is False


def test_a_robot_following_the_scripted_operator_ends_at_its_goal(talos):
    world = World(talos)
    start = world.observe().hand_pos[1]
    goal = start + np.array([0.05, 0.03, 0.05])
    op = ScriptedOperator({"right": [Waypoint(goal, 0.6)]})
    log = run(world, HandImpedanceController(talos, stiffness=1500.0, damping=80.0, posture_stiffness=5.0), op, 1.0)
    assert np.allclose(log["cmd_pos"][-1, 1], goal, atol=1e-12)
    assert np.linalg.norm(log["hand_pos"][-1, 1] - goal) < 0.01  # m
    assert np.all(np.isnan(log["cmd_pos"][:, 0]))  # the left hand was not commanded


def test_scripted_noise_has_the_set_standard_deviation_and_is_reproducible_for_a_seed():
    times = np.arange(0, 2.0, 1e-3)
    ref = np.array([c.hands["right"].position for c in commands(script(), times)])
    noisy = np.array([c.hands["right"].position for c in commands(script(noise=0.002, rng=np.random.default_rng(1)), times)])
    again = np.array([c.hands["right"].position for c in commands(script(noise=0.002, rng=np.random.default_rng(1)), times)])
    std = (noisy - ref).std(axis=0)
    assert np.all(np.abs(std - 0.002) < 0.1 * 0.002)
    assert np.array_equal(noisy, again)


def test_tremor_is_a_sinusoid_at_the_set_frequency_and_amplitude():
    times = np.arange(0, 2.0, 1e-3)
    ref = np.array([c.hands["right"].position for c in commands(script(), times)])
    op = script(tremor=0.001, tremor_frequency=9.0, rng=np.random.default_rng(2))
    shake = np.array([c.hands["right"].position for c in commands(op, times)]) - ref
    amplitude = np.linalg.norm(shake, axis=1)
    assert abs(amplitude.max() - 0.001) < 1e-6
    spectrum = np.abs(np.fft.rfft(shake[:, 0] + shake[:, 1] + shake[:, 2]))
    freqs = np.fft.rfftfreq(len(times), 1e-3)
    assert abs(freqs[np.argmax(spectrum)] - 9.0) < 0.5 + 1e-9  # Hz (resolution 0.5 Hz)


def test_latency_delays_the_command_and_nothing_arrives_before_it():
    times = np.arange(0, 1.0, 1e-3)
    fresh = commands(script(), times)
    late = commands(script(latency=0.05), times)
    assert all(c is None for c in late[:50])
    for k in range(50, len(times)):
        assert np.allclose(late[k].hands["right"].position, fresh[k - 50].hands["right"].position, atol=1e-12)
        assert abs(late[k].t - times[k - 50]) < 1e-12  # the time stamp says how old it is


def test_bias_offsets_every_command_by_a_constant():
    times = np.arange(0, 1.0, 0.01)
    bias = np.array([0.01, -0.02, 0.0])
    for c0, c1 in zip(commands(script(), times), commands(script(bias=bias), times)):
        assert np.allclose(c1.hands["right"].position - c0.hands["right"].position, bias, atol=1e-12)


def test_dropouts_appear_in_the_log_at_the_set_times(talos):
    world = World(talos)
    op = ScriptedOperator({"right": [Waypoint(world.observe().hand_pos[1], 1.0)]}, dropouts=[(0.2, 0.35), (0.7, 0.75)])
    log = run(world, HandImpedanceController(talos), op, 1.0)
    t = log["t"]
    down = ((t >= 0.2 - 1e-9) & (t < 0.35 - 1e-9)) | ((t >= 0.7 - 1e-9) & (t < 0.75 - 1e-9))
    assert np.array_equal(~log["link_up"], down)
    assert np.all(np.isnan(log["cmd_pos"][down])) and np.all(np.isfinite(log["cmd_pos"][~down][:, 1]))
    assert np.all(np.isnan(log["cmd_t"][down]))


def test_operator_inputs_are_checked_where_they_enter():
    with pytest.raises(InputError, match="duration"):
        Waypoint(GOAL_A, -1.0)
    with pytest.raises(InputError, match="position"):
        Waypoint([0.0, np.nan, 0.0], 1.0)
    with pytest.raises(InputError, match="rng"):
        script(noise=0.01)
    with pytest.raises(InputError, match="dropouts"):
        script(dropouts=[(0.5, 0.2)])
    with pytest.raises(NotPositiveDefiniteError, match="variance"):
        script(variance=-1.0)
    with pytest.raises(NotPositiveDefiniteError, match="covariance"):
        OperatorCommand(0.0, {"left": HandCommand(START)}, {"left": np.diag([1.0, -1.0, 1.0])})
    with pytest.raises(InputError, match="velocity"):
        HandCommand(START, [0.0, np.inf, 0.0])


# ---------------------------------------------------------------------------------------------------------
# recorded


def test_recorded_operator_replays_the_logged_commands(talos):
    world = World(talos)
    hand = world.observe().hand_pos[1]
    op = ScriptedOperator(
        {"right": [Waypoint(hand + [0.03, 0.0, 0.02], 0.3, grasp=True)]},
        rng=np.random.default_rng(4),
        noise=0.001,
        dropouts=[(0.1, 0.15)],
        variance=2e-4,
    )
    ctrl = HandImpedanceController(talos)
    first = run(world, ctrl, op, 0.4)
    world.reset()
    replay = run(world, ctrl, RecordedOperator(first), 0.4)
    for key in ("cmd_pos", "cmd_vel", "cmd_cov", "cmd_grasp", "cmd_t", "link_up"):
        assert np.array_equal(replay[key], first[key], equal_nan=key != "link_up"), key
    assert np.array_equal(replay["q"], first["q"])  # same commands, same deterministic world


# ---------------------------------------------------------------------------------------------------------
# network


def test_udp_operator_receives_a_circle_from_another_process_and_rejects_bad_messages():
    centre, radius = [0.4, -0.3, -0.1], 0.03
    # generous max_age: on a loaded machine a poll may come late, and age counts the wait in the socket
    with UDPOperator(port=0, max_age=1.0, timeout=0.5) as op:
        client = subprocess.Popen(
            [sys.executable, str(CLIENT), "--port", str(op.port), "--duration", "1.0", "--rate", "200",
             "--centre", *map(str, centre), "--radius", str(radius), "--inject-bad"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        received = []
        deadline = time.monotonic() + 10.0
        try:
            while client.poll() is None and time.monotonic() < deadline:
                cmd = op.command(time.monotonic(), None)
                if cmd is not None:
                    received.append(cmd.hands["right"].position)
                time.sleep(0.005)
        finally:
            if client.poll() is None:
                client.kill()
            client.wait(timeout=5)
        assert client.returncode == 0, client.stderr.read().decode()
        op.poll()
        assert op.accepted > 100
        assert dict(op.rejected) == {"malformed": 1, "nonfinite": 1, "out_of_range": 1, "stale": 1, "out_of_order": 1, "too_large": 0, "flood": 0}
        pos = np.array(received)
        assert np.all(np.abs(pos[:, 0] - centre[0]) < 1e-12)
        assert np.allclose(np.hypot(pos[:, 1] - centre[1], pos[:, 2] - centre[2]), radius, atol=1e-9)
        assert np.ptp(pos[:, 1]) > radius  # it went round, not one point
        time.sleep(0.6)
        assert op.command(time.monotonic(), None) is None  # silent for longer than the timeout: link down


def send(port: int, payload) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.sendto(payload if isinstance(payload, bytes) else json.dumps(payload).encode(), ("127.0.0.1", port))
    s.close()


def test_udp_operator_counts_each_kind_of_bad_message_and_never_passes_one_on():
    now = [100.0]
    with UDPOperator(port=0, hands=("left",), workspace=((-1, -1, -1), (1, 1, 1)), clock=lambda: now[0]) as op:
        good = {"t": 5.0, "seq": 1, "hands": {"left": {"position": [0.1, 0.2, 0.3]}}}
        send(op.port, good)
        time.sleep(0.05)
        assert np.allclose(op.command(0.0, None).hands["left"].position, [0.1, 0.2, 0.3])
        bad = [
            (b"\xff\xfe", "malformed"),
            (b"[1, 2]", "malformed"),
            ({"t": 5.0, "seq": 2, "hands": {"right": {"position": [0, 0, 0]}}}, "malformed"),
            ({"t": 5.0, "seq": 2, "hands": {"left": {"position": [0, 0]}}}, "malformed"),
            ({"t": 5.0, "seq": 2, "hands": {"left": {"position": [0, 0, 0]}}, "variance": "high"}, "malformed"),
            (b'{"t": 5.0, "seq": 2, "hands": {"left": {"position": [0, Infinity, 0]}}}', "nonfinite"),
            ({"t": 5.0, "seq": 2, "hands": {"left": {"position": [0, 0, 2.0]}}}, "out_of_range"),
            ({"t": 5.0, "seq": 2, "hands": {"left": {"position": [0, 0, 0], "velocity": [100, 0, 0]}}}, "out_of_range"),
            ({"t": 4.0, "seq": 2, "hands": {"left": {"position": [0, 0, 0]}}}, "stale"),
            ({"t": 5.0, "seq": 1, "hands": {"left": {"position": [0, 0, 0]}}}, "out_of_order"),
        ]
        for payload, _ in bad:
            send(op.port, payload)
        time.sleep(0.05)
        cmd = op.command(0.0, None)
        assert np.allclose(cmd.hands["left"].position, [0.1, 0.2, 0.3])  # still the last good one
        expected = {r: sum(1 for _, reason in bad if reason == r) for r in UDPOperator.REASONS}
        assert dict(op.rejected) == expected and op.accepted == 1
        now[0] += 1.0  # a second of silence
        assert op.command(0.0, None) is None


# issue 17, classes 2 and 3: a hostile or broken sender, a poisoned clock


def _line(t: float, seq: int, pos=(0.1, 0.2, 0.3), **extra) -> bytes:
    return json.dumps({"t": t, "seq": seq, "hands": {"left": {"position": list(pos)}}, **extra}).encode()


def test_udp_parser_fuzz_random_bytes_huge_numbers_deep_nesting_poisoned_stamps_all_counted():
    rng = np.random.default_rng(17)
    hostile = [
        b'{"t": 1' + b"0" * 400 + b', "seq": 1, "hands": {"left": {"position": [0, 0, 0]}}}',  # huge int t
        b'{"t": 1.0, "seq": 1' + b"0" * 400 + b', "hands": {"left": {"position": [0, 0, 0]}}}',  # huge seq
        b'{"t": 1.0, "seq": 3, "hands": {"left": {"position": [1' + b"0" * 400 + b', 0, 0]}}}',  # huge position
        b'{"t": 1.0, "seq": 3, "hands": {"left": {"position": [0, 0, 0]}}, "variance": 1' + b"0" * 400 + b"}",
        b'{"t": 1.0, "seq": 3, "hands": {"left": {"position": [0, 0, 0]}}, "variance": 1e308}',
        b'{"t": 1.0, "seq": 3, "hands": {"left": {"position": [0, 0, 0]}}, "variance": 1e-320}',
        b"[" * 100000 + b"]" * 100000,  # nesting far past the recursion limit
        b'{"t": 1.0, "seq": 3, "hands": {"left": {"position": ' + b"[" * 5000 + b"]" * 5000 + b"}}}",
        b'{"t": 1e300, "seq": 3, "hands": {"left": {"position": [0, 0, 0]}}}',
        b"",
    ]
    now = [1000.0]
    sent = 0
    with UDPOperator(port=0, hands=("left",), workspace=((-1, -1, -1), (1, 1, 1)), clock=lambda: now[0]) as op:
        seq = 0
        for k in range(600):
            now[0] += 0.01
            seq += 1
            r = k % 6
            if r == 3:
                data = hostile[(k // 6) % len(hostile)]
            elif r == 4:
                data = rng.bytes(int(rng.integers(1, 300)))
            elif r == 5:  # a poisoned stamp: far in the future or far in the past
                data = _line(now[0] - 900.0 + float(rng.choice([-1e4, 1e4])), seq)
            else:
                data = _line(now[0] - 900.0, seq)  # the honest sender (clock 900 s behind ours)
            op.receive(data, now[0])
            sent += sum(1 for line in data.decode("utf-8", "replace").splitlines() if line.strip()) if _utf8(data) else 1
            cmd = op.command(now[0], None)
            if r < 3:  # the honest message just sent is the one in use: nothing locked the sender out
                assert cmd is not None and np.allclose(cmd.hands["left"].position, [0.1, 0.2, 0.3])
        assert op.accepted + sum(op.rejected.values()) == sent
        assert op.accepted == 300  # every honest message, none of the others
        assert op.rejected["malformed"] > 0 and op.rejected["nonfinite"] > 0 and op.rejected["out_of_range"] > 0


def test_a_udp_flood_of_short_lines_cannot_stall_the_tick_and_the_newest_message_still_drives_it(monkeypatch):
    """One 64 KB datagram of ``1\\n`` lines took 250 ms to parse on ecad187 (every line parsed in the
    tick that drains the socket). The poll parses at most POLL_LINES lines of the newest datagrams;
    the rest is counted (flood, too_large), and the honest message sent last is the one in use."""
    parsed = []
    real = UDPOperator._parse
    monkeypatch.setattr(UDPOperator, "_parse", lambda self, line, arrival: parsed.append(1) or real(self, line, arrival))
    now = [100.0]
    with UDPOperator(port=0, hands=("left",), workspace=((-1, -1, -1), (1, 1, 1)), clock=lambda: now[0]) as op:
        op.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        send(op.port, b"1\n" * 30000)  # 60 KB: one oversized datagram
        for _ in range(20):
            send(op.port, b"1\n" * 1000)  # 2 KB each: 20000 short malformed lines
        send(op.port, _line(100.0, 1))  # the honest sender's newest message
        time.sleep(0.05)
        cmd = op.command(0.0, None)
        assert len(parsed) <= 64  # on ecad187: 50000 lines parsed in one tick
        assert cmd is not None and np.allclose(cmd.hands["left"].position, [0.1, 0.2, 0.3]) and op.accepted == 1
        assert op.rejected["flood"] == 21  # counted, not silently lost
        send(op.port, b"1\n" * 30000)  # the oversized datagram alone: refused unread
        time.sleep(0.05)
        cmd = op.command(0.0, None)
        assert len(parsed) <= 64 and op.rejected["too_large"] == 1
        assert np.allclose(cmd.hands["left"].position, [0.1, 0.2, 0.3])


def _utf8(data: bytes) -> bool:
    try:
        data.decode("utf-8")
        return True
    except UnicodeDecodeError:
        return False


@pytest.mark.parametrize("first_offset", [+50.0, -50.0])
def test_one_stale_or_future_first_stamp_does_not_lock_the_operator_out(first_offset):
    now = [100.0]
    with UDPOperator(port=0, hands=("left",), clock=lambda: now[0]) as op:
        op.receive(_line(now[0] - first_offset, 1), now[0])  # the very first message is the bad one
        accepted = []
        for seq in range(2, 12):
            now[0] += 0.01
            op.receive(_line(now[0], seq), now[0])
            accepted.append(op.accepted)
        # at most one honest message is lost while the estimate sees the outlier, then every one counts
        assert accepted[-1] >= 9 and np.all(np.diff(accepted[1:]) == 1)
        assert op.command(now[0], None) is not None


def test_a_sender_clock_that_jumps_back_is_followed_within_the_offset_window():
    now = [100.0]
    with UDPOperator(port=0, hands=("left",), clock=lambda: now[0], offset_window=1.0) as op:
        for seq in range(1, 301):  # 3 s at 100 Hz; the sender's clock jumps back by 5 s at 1 s
            now[0] += 0.01
            op.receive(_line(now[0] - (5.0 if seq > 100 else 0.0), seq), now[0])
        assert op.command(now[0], None) is not None
        assert op.rejected["stale"] <= 110  # about one window of messages, then followed again


def test_an_operator_variance_beyond_the_bounds_is_an_input_error():
    hand = {"right": HandCommand([0.4, -0.3, -0.1])}
    for bad in (1e308, 1e-300):
        with pytest.raises(NotPositiveDefiniteError):
            OperatorCommand.with_variance(0.0, hand, bad)


def test_clock_offset_is_the_windowed_minimum_without_future_outliers_as_the_sorted_formula_gives():
    # the sorted window kept by insertion (perf18) against the formula it replaces: every estimate equal
    rng = np.random.default_rng(3)
    with UDPOperator(port=0, hands=("left",), offset_window=0.5, max_age=0.05) as op:
        window, arrival = [], 0.0
        for _ in range(3000):
            arrival += float(rng.exponential(0.004))
            offset = float(rng.normal(0.0, 0.01)) + (float(rng.choice([-1.0, 1.0])) if rng.random() < 0.05 else 0.0)
            if rng.random() < 0.02:
                offset = window[-1][1] if window else offset  # ties
            window.append((arrival, offset))
            while len(window) > op.OFFSET_SAMPLES or (len(window) > 1 and window[0][0] < arrival - op.offset_window):
                window.pop(0)
            values = sorted(o for _, o in window)
            median = values[(len(values) - 1) // 2]
            expected = next(o for o in values if o >= median - op.max_age)
            assert op._clock_offset(arrival, offset) == expected
        assert op._sorted_offsets == sorted(o for _, o in op._offsets)


def test_a_message_used_at_later_ticks_gives_the_same_command_with_its_age_advanced():
    now = [100.0]
    with UDPOperator(port=0, hands=("left",), clock=lambda: now[0]) as op:
        op.receive(_line(now[0], 1), now[0])
        first = op.command(5.0, None)
        now[0] += 0.003
        later = op.command(5.003, None)
        assert later is not first and later.t == pytest.approx(first.t) and later.engaged == first.engaged
        assert later.hands is first.hands and set(later.covariance) == {"left"}
        np.testing.assert_array_equal(later.covariance["left"], op.variance * np.eye(3))
        np.testing.assert_array_equal(later.hands["left"].position, first.hands["left"].position)
        with pytest.raises(dataclasses.FrozenInstanceError):
            later.t = 1.0
        now[0] += 0.01
        op.receive(_line(now[0], 2, pos=(0.15, 0.2, 0.3)), now[0])  # a new message: a new command
        assert op.command(5.013, None).hands["left"].position[0] == 0.15
