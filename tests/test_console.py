"""The console without a browser: the message protocol, the operator, determinism, the server's rules."""

from __future__ import annotations

import json
import time
import types
import urllib.error
import urllib.request

import numpy as np
import pytest

from teleassist.console.operator import ENGAGED_SUPPORTED, ConsoleOperator
from teleassist.console.protocol import REASONS, Rejected, parse


# -- protocol ----------------------------------------------------------------------------------


def test_valid_messages_become_events():
    event, seq, stamp = parse('{"type": "input", "seq": 3, "stamp": 12.5, "clutch": true, "axes": [0, 0.6, -0.8]}')
    assert event == {"type": "input", "clutch": True, "axes": [0.0, 0.6, -0.8]} and seq == 3 and stamp == 12.5
    assert parse('{"type": "mode", "mode": "teleop"}')[0] == {"type": "mode", "mode": "teleop"}
    assert parse('{"type": "reset"}')[0] == {"type": "reset", "seed": None}
    assert parse('{"type": "reset", "seed": 7}')[0] == {"type": "reset", "seed": 7}
    assert parse('{"type": "grasp", "close": false}')[0] == {"type": "grasp", "close": False}
    # a unit direction rounded to 1e-4 on the page may be a hair longer than 1: accepted, rescaled
    axes = parse('{"type": "input", "clutch": true, "axes": [0.7072, 0.7072, 0]}')[0]["axes"]
    assert np.linalg.norm(axes) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    "message, reason",
    [
        ("garbage{", "malformed"),
        ("[]", "malformed"),
        ("[" * 1500, "malformed"),
        (b"\x00\x01", "binary"),
        ("x" * 5000, "too_large"),
        ('{"type": "mode", "mode": "evil"}', "malformed"),
        ('{"type": "input", "clutch": 1, "axes": [0, 0, 0]}', "malformed"),
        ('{"type": "input", "clutch": true, "axes": [0, 0]}', "malformed"),
        ('{"type": "input", "clutch": true, "axes": [NaN, 0, 0]}', "nonfinite"),
        ('{"type": "input", "clutch": true, "axes": [Infinity, 0, 0]}', "nonfinite"),
        ('{"type": "input", "clutch": true, "axes": [1e308, 0, 0]}', "out_of_range"),
        ('{"type": "input", "clutch": true, "axes": [0.8, 0.8, 0]}', "out_of_range"),
        ('{"type": "reset", "seed": -4}', "out_of_range"),
        ('{"type": "reset", "seed": true}', "malformed"),
        ('{"type": "input", "seq": "1", "clutch": true, "axes": [0, 0, 0]}', "malformed"),
    ],
)
def test_bad_messages_are_rejected_with_a_reason(message, reason):
    with pytest.raises(Rejected) as err:
        parse(message)
    assert err.value.reason == reason


def test_random_bytes_never_raise_anything_but_rejected():
    rng = np.random.default_rng(0)
    pieces = ['{"type":', '"input"', '"axes"', "[", "]", "{", "}", ",", ":", "1e999", "-0", "null", "true", '"', "\\u0000", "NaN"]
    for _ in range(2000):
        if rng.random() < 0.5:
            message = "".join(rng.choice(pieces, size=rng.integers(1, 30)))
        else:
            message = bytes(rng.integers(0, 256, size=rng.integers(0, 64), dtype=np.uint8)).decode("latin-1")
        try:
            parse(message)
        except Rejected as r:
            assert r.reason in REASONS


# -- operator ----------------------------------------------------------------------------------


class _Obs:
    hand_names = ("left", "right")

    def __init__(self, right=(0.4, -0.3, 0.1)):
        self.hand_pos = np.array([[0.4, 0.3, 0.1], right], float)

    def hand_index(self, hand):
        return self.hand_names.index(hand)


def test_the_clutch_indexes_at_the_hand_and_the_keys_are_a_rate():
    op = ConsoleOperator(["right"], speed=0.2)
    obs = _Obs()
    op.submit({"type": "link", "up": True})
    first = op.command(0.0, obs)  # link up, clutch released: no input
    assert (first is None) if not ENGAGED_SUPPORTED else (first.engaged is False)
    op.submit({"type": "input", "clutch": True, "axes": [0.0, 0.0, 1.0]})
    cmds = [op.command(k * 1e-3, obs) for k in range(1, 501)]
    # pressed at the hand (no jump), then 0.2 m/s upwards for 0.5 s: 10 cm (± one tick)
    assert np.allclose(cmds[0].hands["right"].position, [0.4, -0.3, 0.1 + 0.2e-3], atol=1e-9)
    assert cmds[-1].hands["right"].position[2] == pytest.approx(0.2, abs=2e-4)
    assert np.allclose(cmds[-1].hands["right"].velocity, [0.0, 0.0, 0.2])
    # released: no input; pressed again: from where the hand is now (indexing)
    op.submit({"type": "input", "clutch": False, "axes": [0.0, 0.0, 0.0]})
    released = op.command(0.6, obs)
    assert released is None or released.engaged is False
    op.submit({"type": "input", "clutch": True, "axes": [0.0, 0.0, 0.0]})
    again = op.command(0.7, _Obs(right=(0.5, -0.2, 0.3)))
    assert np.allclose(again.hands["right"].position, [0.5, -0.2, 0.3])
    # link down: no command, and the clutch is dropped
    op.submit({"type": "link", "up": False})
    assert op.command(0.8, obs) is None and not op.clutch
    assert [ev["type"] for _, ev in op.events] == ["link", "input", "input", "input", "link"]


def test_the_target_stays_in_the_workspace():
    op = ConsoleOperator(["right"], speed=1.0, workspace=((-1, -1, -1), (1, 1, 0.15)))
    obs = _Obs()
    op.submit({"type": "link", "up": True})
    op.submit({"type": "input", "clutch": True, "axes": [0.0, 0.0, 1.0]})
    for k in range(200):
        cmd = op.command(k * 1e-3, obs)
    assert cmd.hands["right"].position[2] == pytest.approx(0.15) and cmd.hands["right"].velocity[2] == 0.0


# -- session: deterministic given the (tick, event) sequence -----------------------------------


def test_a_session_replays_bit_identically_from_its_events(tmp_path):
    from teleassist.console.session import ConsoleSession

    script = {
        0: [{"type": "link", "up": True}],
        20: [{"type": "input", "clutch": True, "axes": [0.0, 0.6, 0.8]}],
        150: [{"type": "mode", "mode": "teleop"}],
        200: [{"type": "grasp", "close": True}],
        250: [{"type": "input", "clutch": False, "axes": [0.0, 0.0, 0.0]}, {"type": "mode", "mode": "shared"}],
        299: [{"type": "reset", "seed": 5}],
    }
    logs = []
    for run_script in (script, None):
        if run_script is None:  # the second run replays what the first one recorded
            run_script = {}
            for tick, ev in logs[0].header["console"]["events"]:
                run_script.setdefault(tick, []).append(ev)
        session = ConsoleSession("valve_turn", seed=3, duration=1.0, realtime=False, save=False, script=run_script)
        session.run(max_trials=1)
        assert session.error is None
        logs.append(session.logs[0])
    first, second = logs
    assert len(first) == 300 and first.header["stop_reason"] == "reset"
    assert first.equal(second)
    modes = first["console_mode"]
    assert modes[100] == 2.0 and modes[200] == 0.0 and modes[-1] == 2.0  # shared, teleop, shared (MODES order)
    right = first.header["hands"].index("right")
    assert np.isfinite(first["cmd_pos"][100, right]).all() and first["link_up"][100]


# -- server ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from teleassist.console.server import ConsoleServer
    from teleassist.console.session import ConsoleSession

    session = ConsoleSession("valve_turn", seed=0, duration=30.0, out=tmp_path_factory.mktemp("console"))
    srv = ConsoleServer(session, port=0)
    srv.start()
    yield srv
    srv.stop()


def _get(url, host=None):
    req = urllib.request.Request(url, headers={"Host": host} if host else {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as err:
        return err.code, b""


def test_the_page_loads_nothing_from_elsewhere(server):
    status, page = _get(server.url)
    assert status == 200 and b'<script src="/meshcat.js">' in page
    assert b"http://" not in page and b"https://" not in page
    status, js = _get(server.url + "meshcat.js")
    assert status == 200 and len(js) > 100_000
    assert _get(server.url, host="evil.example:80")[0] == 403  # DNS rebinding
    assert _get(server.url + "nothing")[0] == 404


def _frame(ws, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = ws.recv(timeout=timeout)
        if isinstance(m, str) and json.loads(m)["type"] == "frame":
            return json.loads(m)
    raise AssertionError("no frame")


def test_one_controller_many_watchers_and_garbage_is_counted(server):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    ws_url = server.url.replace("http://", "ws://") + "ws"
    with pytest.raises(InvalidStatus):
        with connect(ws_url, origin="http://evil.example"):
            pass
    with connect(ws_url) as first, connect(ws_url) as second:
        assert json.loads(first.recv())["role"] == "control"
        assert json.loads(second.recv())["role"] == "watch"
        session = server.session
        refused = session.rejected["not_controller"]
        before = sum(session.rejected.values())
        second.send(json.dumps({"type": "reset"}))
        for garbage in ("garbage{", b"\x00binary", "x" * 10000, '{"type": "input", "clutch": true, "axes": [NaN, 0, 0]}'):
            first.send(garbage)
        t0 = _frame(first)["readout"]["t"]
        deadline = time.monotonic() + 30
        while sum(session.rejected.values()) < before + 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert session.rejected["not_controller"] == refused + 1
        assert sum(session.rejected.values()) == before + 5
        deadline = time.monotonic() + 120
        r = _frame(second)["readout"]  # the watcher gets the same frames: the loop went on
        while r["t"] <= t0 and time.monotonic() < deadline:
            r = _frame(second)["readout"]
        assert r["t"] > t0 and r["trial"] == 1 and r["watchers"] == 1 and session.error is None


# -- devices and the command line --------------------------------------------------------------


def test_a_6dof_mouse_is_a_rate_device_with_a_clutch_button():
    from teleassist.console.devices import SpaceMouse

    state = types.SimpleNamespace(x=0.5, y=0.05, z=-0.3, buttons=[1, 0])
    event, right = SpaceMouse.event_of(state)
    assert event == {"type": "input", "clutch": True, "axes": [0.0, -0.5, -0.3]} and right is False
    opened = types.SimpleNamespace(open=lambda: False)
    with pytest.raises(Exception, match="no 6-DoF mouse found"):
        SpaceMouse(ConsoleOperator(["right"]), module=opened)


def test_pyspacemouse_absent_gives_a_clear_message():
    pytest.importorskip("teleassist")
    try:
        import pyspacemouse  # noqa: F401

        pytest.skip("pyspacemouse is installed here")
    except ImportError:
        pass
    from teleassist.console.devices import DeviceError, SpaceMouse

    with pytest.raises(DeviceError, match=r"pip install 'teleassist\[spacemouse\]'"):
        SpaceMouse(ConsoleOperator(["right"]))


def test_listening_beyond_loopback_needs_a_flag(capsys):
    from teleassist.cli import main

    assert main(["console", "valve_turn", "--host", "0.0.0.0"]) == 2
    assert "--allow-remote" in capsys.readouterr().err


def test_vertex_clustering_keeps_the_shape_with_fewer_triangles():
    from teleassist.console.view import decimate

    # a unit sphere of 20 000 triangles
    n = 100
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, n), indexing="ij")
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    vertices, kept = decimate(v, faces, 0.1)
    assert len(kept) < 0.2 * len(faces) and kept.max() < len(vertices)
    assert np.abs(np.linalg.norm(vertices, axis=1) - 1.0).max() < 0.1  # merged points stay on it (within a cell)


def test_quadric_simplification_meets_the_triangle_budget_and_keeps_the_shape():
    pytest.importorskip("fast_simplification")
    from teleassist.console.view import _mesh_triangles, simplify

    n = 100  # a unit sphere of ~20 000 triangles, as above
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, n), indexing="ij")
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    vertices, kept = simplify(v, faces, 500)
    assert len(kept) <= 1.1 * 500 and kept.max() < len(vertices)
    assert np.abs(np.linalg.norm(vertices, axis=1) - 1.0).max() < 0.05  # the points stay on the sphere (5 %)
    assert _mesh_triangles([10000, 1000, 10], 1101) == [1000, 100, 10]  # shares of the budget, a floor, never more than a mesh has


def test_the_udp_bridge_drives_while_the_page_clutch_is_released():
    from teleassist.sim.operators import HandCommand, OperatorCommand

    bridged = OperatorCommand.with_variance(0.0, {"right": HandCommand([0.5, -0.3, 0.2])}, 1e-4)
    bridge = types.SimpleNamespace(command=lambda t, obs: bridged, spec=lambda: {"kind": "stand-in"})
    op = ConsoleOperator(["right"], bridge=bridge)
    obs = _Obs()
    assert op.command(0.0, obs) is bridged  # no page at all
    op.submit({"type": "link", "up": True})
    assert op.command(0.001, obs) is bridged  # page connected, clutch released
    op.submit({"type": "input", "clutch": True, "axes": [0.0, 0.0, 0.0]})
    assert np.allclose(op.command(0.002, obs).hands["right"].position, [0.4, -0.3, 0.1])  # the page's clutch wins
    assert op.spec()["bridge"] == {"kind": "stand-in"}
