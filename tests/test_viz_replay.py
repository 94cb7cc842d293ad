"""Static HTML replay (teleassist.viz.replay): what the file holds, built without any server."""

from __future__ import annotations

import base64
import re
import subprocess

import numpy as np
import pinocchio as pin
import pytest
import umsgpack

from teleassist.errors import InputError
from teleassist.robot import load_robot
from teleassist.viz import replay
from teleassist.viz.demo import demo_log

FPS = 20.0
DURATION = 1.0  # [s]


@pytest.fixture(scope="module")
def robot():
    return load_robot("talos_upper")


@pytest.fixture(scope="module")
def log(robot):
    return demo_log(robot, duration=DURATION, dt=0.01)


@pytest.fixture(scope="module")
def html(robot, log, tmp_path_factory):
    """The replay of a 1 s run, written while any attempt to start a process fails loudly."""
    mp = pytest.MonkeyPatch()
    spawned = []

    def refuse(*args, **kwargs):
        spawned.append(args)
        raise AssertionError(f"the static replay tried to start a process: {args!r}")

    import meshcat.servers.zmqserver
    import meshcat.visualizer

    mp.setattr(subprocess, "Popen", refuse)
    mp.setattr(meshcat.servers.zmqserver, "start_zmq_server_as_subprocess", refuse)
    mp.setattr(meshcat.visualizer, "start_zmq_server_as_subprocess", refuse)
    try:
        path = replay.static_html(log, tmp_path_factory.mktemp("replay") / "run.html", fps=FPS, robot=robot)
    finally:
        mp.undo()
    assert spawned == []
    return path.read_text(encoding="utf-8")


def _commands(html: str) -> list[dict]:
    """The meshcat commands embedded in the page (base64 msgpack)."""
    blobs = re.findall(r'replayCommand\("([A-Za-z0-9+/=]+)"\);', html)
    return [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


def _animation(html: str) -> dict[str, dict]:
    """Animation clips by node path (``/meshcat/...``)."""
    (command,) = [c for c in _commands(html) if c["type"] == "set_animation"]
    return {a["path"]: a["clip"] for a in command["animations"]}


def test_replay_is_built_without_a_server_process(html):
    # The fixture refused every process start; reaching here means none was attempted.
    assert html.startswith("<!DOCTYPE html>")
    assert "new MeshCat.Viewer(" in html


def test_every_robot_visual_node_has_one_clip_with_position_quaternion_and_scale(html, robot):
    clips = _animation(html)
    names = [g.name for g in robot.visual_model().geometryObjects]
    assert len(names) == 52
    for name in names:
        clip = clips[f"/meshcat/robot/visuals/{name}"]
        assert sorted(track["name"] for track in clip["tracks"]) == [".position", ".quaternion", ".scale"]


def test_mirrored_meshes_carry_their_negative_scale_in_the_animation(html, robot):
    clips = _animation(html)
    mirrored = [g for g in robot.visual_model().geometryObjects if np.any(g.meshScale < 0)]
    assert len(mirrored) >= 7  # Talos's right arm links are the left ones mirrored in y
    for g in mirrored:
        (scale,) = [t for t in clips[f"/meshcat/robot/visuals/{g.name}"]["tracks"] if t["name"] == ".scale"]
        for key in scale["keys"]:
            np.testing.assert_allclose(key["value"], g.meshScale, atol=1e-6)


def test_moving_link_has_one_key_per_frame_and_matches_forward_kinematics(html, robot, log):
    clips = _animation(html)
    name = "arm_right_7_link_0"
    tracks = {t["name"]: t for t in clips[f"/meshcat/robot/visuals/{name}"]["tracks"]}
    keys = tracks[".position"]["keys"]
    assert len(keys) == int(DURATION * FPS) + 1
    vm = robot.visual_model()
    gid = vm.getGeometryId(name)
    data, gdata = robot.model.createData(), pin.GeometryData(vm)
    frame = 10  # t = 0.5 s: row 50 of the 100 Hz log
    pin.updateGeometryPlacements(robot.model, data, vm, gdata, log["q"][50])
    assert keys[frame]["time"] == frame
    np.testing.assert_allclose(keys[frame]["value"], gdata.oMg[gid].translation, atol=1e-6)  # float32 [m]
    quat = np.asarray(tracks[".quaternion"]["keys"][frame]["value"])
    expected = pin.Quaternion(gdata.oMg[gid].rotation).coeffs()
    assert min(np.abs(quat - expected).max(), np.abs(quat + expected).max()) < 1e-6


def test_static_nodes_keep_two_keys(html):
    clips = _animation(html)
    tracks = {t["name"]: t for t in clips["/meshcat/robot/visuals/leg_left_4_link_0"]["tracks"]}
    assert len(tracks[".position"]["keys"]) == 2  # legs are locked: first and last key only


def test_valve_is_drawn_and_turns_with_the_logged_angle(html, log):
    commands = _commands(html)
    valve_paths = {c["path"] for c in commands if c["type"] == "set_object" and c["path"].startswith("/meshcat/valve/")}
    assert any(p.endswith("valve/handle") for p in valve_paths)
    assert any("valve/rim_" in p for p in valve_paths)
    clips = _animation(html)
    handle = {t["name"]: t for t in clips["/meshcat/valve/visuals/valve/handle"]["tracks"]}
    first = np.asarray(handle[".position"]["keys"][0]["value"])
    last = np.asarray(handle[".position"]["keys"][-1]["value"])
    # The handle sits on the 0.15 m rim; the valve turned by valve_angle[-1] rad about its axis.
    radius = 0.15
    chord = 2 * radius * np.sin(0.5 * (log["valve_angle"][-1] - log["valve_angle"][0]))
    np.testing.assert_allclose(np.linalg.norm(last - first), chord, atol=1e-4)


def test_stiffness_ellipsoids_follow_the_hands_with_axes_from_the_logged_stiffness(html, log):
    clips = _animation(html)
    for h, hand in enumerate(("left", "right")):
        tracks = {t["name"]: t for t in clips[f"/meshcat/stiffness/{hand}"]["tracks"]}
        frame, row = 10, 50
        np.testing.assert_allclose(tracks[".position"]["keys"][frame]["value"], log["hand_pos"][row, h], atol=1e-6)
        _, axes = replay.stiffness_ellipsoid(log["stiffness"][row, h])
        np.testing.assert_allclose(tracks[".scale"]["keys"][frame]["value"], axes, atol=1e-6)  # [m], float32


def test_command_target_is_hidden_while_the_link_is_down(html, log):
    clips = _animation(html)
    tracks = {t["name"]: t for t in clips["/meshcat/command/left"]["tracks"]}
    visible = tracks[".visible"]["keys"]
    rows = np.clip((np.array([k["time"] for k in visible]) / FPS / 0.01).round().astype(int), 0, len(log["t"]) - 1)
    assert [k["value"] for k in visible] == [bool(log["link_up"][r]) for r in rows]
    assert False in [k["value"] for k in visible] and True in [k["value"] for k in visible]


def test_scene_frames_and_paths_are_drawn(html):
    paths = {c["path"] for c in _commands(html) if c["type"] == "set_object"}
    assert {"/meshcat/frames/world", "/meshcat/frames/valve"} <= paths
    assert {"/meshcat/paths/planned/left", "/meshcat/paths/executed/right"} <= paths


def test_page_names_no_external_url(html):
    # meshcat's bundle mentions the XHTML namespace (an identifier, not a load); nothing else.
    urls = set(re.findall(r"https?://[^\s\"'`)<>]+", html))
    assert urls <= {"http://www.w3.org/1999/xhtml"}
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)\s*=", html, flags=re.IGNORECASE)
    assert not re.search(r"\bimport\s*\(", html)
    assert "fetch(" not in html.split("</script>", 1)[1]  # beyond meshcat's bundle: no request at all


def test_page_is_self_contained_with_meshcat_inlined(html):
    import os

    from meshcat.servers.zmqserver import VIEWER_ROOT

    size = os.path.getsize(os.path.join(VIEWER_ROOT, "main.min.js"))
    assert len(html) > size  # three.js + meshcat are in the page
    assert html.count("<script") == 3


def test_stiffness_ellipsoid_axes_are_r_ref_sqrt_k_ref_over_k_along_eigenvectors():
    R = pin.utils.rotate("z", 0.3) @ pin.utils.rotate("x", -0.7)
    k = np.array([50.0, 400.0, 1600.0])  # [N/m]
    rotation, axes = replay.stiffness_ellipsoid(R @ np.diag(k) @ R.T)
    np.testing.assert_allclose(axes, replay.R_REF * np.sqrt(replay.K_REF / k), rtol=1e-9)
    np.testing.assert_allclose(np.abs(rotation.T @ R), np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)


def test_fps_sets_the_number_of_frames(robot, log):
    scene = replay.scene_from_log(log, robot=robot)
    rows = replay._sample_indices(scene.t, 10.0)
    assert rows.tolist() == list(range(0, 101, 10))


@pytest.mark.parametrize("fps", [0, -5, float("nan"), 1000])
def test_bad_fps_is_refused(robot, log, tmp_path, fps):
    with pytest.raises(InputError, match="fps"):
        replay.static_html(log, tmp_path / "x.html", fps=fps, robot=robot)


def test_log_without_q_is_refused_by_name(robot):
    with pytest.raises(InputError, match="'q'"):
        replay.scene_from_log({"t": np.arange(3.0)}, robot=robot)


def test_infinite_stiffness_is_refused(robot, log):
    arrays = {k: np.array(log[k]) for k in log.keys()}
    arrays["stiffness"][3, 0, 0, 0] = np.inf
    with pytest.raises(InputError, match="stiffness"):
        replay.scene_from_log(arrays, robot=robot, objects=[])


def test_controller_arrays_for_one_hand_are_placed_at_the_controlled_hand(robot, log):
    arrays = {k: np.array(log[k]) for k in log.keys()}
    arrays["stiffness"] = arrays["stiffness"][:, 1:]  # the controller drives the right hand only
    arrays["header"] = {"hands": ["left", "right"], "controlled_hands": ["right"]}
    scene = replay.scene_from_log(arrays, robot=robot, objects=[])
    assert np.isnan(scene.stiffness[:, 0]).all()
    np.testing.assert_array_equal(scene.stiffness[:, 1], log["stiffness"][:, 1])
    html = replay.render_html(scene, fps=5)
    assert "/meshcat/stiffness/right" in _animation(html)
    assert "/meshcat/stiffness/left" not in _animation(html)


def test_controller_arrays_for_unnamed_hands_are_refused(robot, log):
    arrays = {"t": log["t"], "q": log["q"], "hand_pos": log["hand_pos"], "stiffness": log["stiffness"][:, 1:]}
    with pytest.raises(InputError, match="controlled_hands"):
        replay.scene_from_log(arrays, robot=robot, objects=[])


def test_saved_log_replays_with_robot_and_objects_from_its_header(log, tmp_path):
    from teleassist.sim.log import Log

    header = dict(log.header, robot={"name": "talos_upper", "source": ""})  # the simulator's form
    path = Log({k: log[k] for k in log.keys()}, header).save(tmp_path / "run.npz")
    html = replay.render_html(replay.scene_from_log(Log.load(path)), fps=5)
    paths = {c["path"] for c in _commands(html) if c["type"] == "set_object"}
    assert "/meshcat/robot/visuals/arm_right_7_link_0" in paths
    assert "/meshcat/valve/visuals/valve/handle" in paths


def test_box_moves_with_its_logged_position_and_quaternion(robot):
    from teleassist.sim.objects import BimanualBox

    box = BimanualBox(pose=pin.SE3(np.eye(3), np.array([0.5, 0.0, 0.0])), name="box")
    t = np.linspace(0.0, 1.0, 11)
    position = np.array([0.5, 0.0, 0.0]) + np.outer(t, [0.0, 0.0, 0.2])  # lifted by 0.2 m
    quaternion = np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1))
    arrays = {"t": t, "q": np.tile(robot.q_default, (t.size, 1)), "box_position": position, "box_quaternion": quaternion}
    scene = replay.scene_from_log(arrays, robot=robot, objects=[box])
    clips = _animation(replay.render_html(scene, fps=10))
    keys = {tr["name"]: tr for tr in clips["/meshcat/box/visuals/box/box"]["tracks"]}[".position"]["keys"]
    np.testing.assert_allclose(keys[0]["value"], [0.5, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(keys[-1]["value"], [0.5, 0.0, 0.2], atol=1e-6)


def test_indexed_mirrored_mesh_times_its_scale_is_pinocchios_mesh(robot):
    vm = robot.visual_model()
    g = vm.geometryObjects[vm.getGeometryId("arm_right_2_link_0")]
    assert np.any(g.meshScale < 0)
    mesh = replay._indexed_mesh(g)
    np.testing.assert_allclose(mesh.vertices * g.meshScale, np.asarray(g.geometry.vertices()), atol=1e-6)  # [m]
    assert mesh.faces.shape == (g.geometry.num_tris, 3)


def test_meshes_are_indexed_by_default_and_files_on_request(robot, log):
    scene = replay.scene_from_log(log, robot=robot)
    path = "/meshcat/robot/visuals/arm_right_2_link_0"
    for meshes, geometry_type in (("indexed", "BufferGeometry"), ("file", "_meshfile")):
        commands = _commands(replay.render_html(scene, fps=2, meshes=meshes))
        (command,) = [c for c in commands if c["type"] == "set_object" and c["path"] == path]
        assert command["object"]["geometries"][0]["type"] == geometry_type
