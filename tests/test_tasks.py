"""Task files: loading, validation errors, scene sampling and scripted demonstrations."""

import math
from pathlib import Path

import numpy as np
import pytest

from teleassist.errors import ConfigError, InputError
from teleassist.scenarios import list_tasks, load_task, tasks_dir


def test_shipped_tasks_are_listed_and_load():
    assert {"valve_turn", "bimanual_reach"} <= set(list_tasks())
    for name in list_tasks():
        task = load_task(name)
        assert task.name == name


def test_unknown_task_names_the_shipped_ones():
    with pytest.raises(ConfigError, match="valve_turn"):
        load_task("no_such_task")


def _write_variant(tmp_path, name, old, new):
    text = (tasks_dir() / f"{name}.toml").read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    "old, new, field",
    [
        ('kind = "valve"', 'kind = "juggling"', "kind"),
        ("n_components = 12", 'n_components = "ten"', "model.n_components"),
        ("operator_variance = 4.0", "operator_variance = -4.0", "sharing.operator_variance"),
        ("stiction = 0.6", "stiction = 0.1", "object.stiction"),
        ('hands = ["right"]', 'hands = ["tail"]', "hands"),
        ("position_min = [0.44, -0.22, -0.12]", "position_min = [0.44, -0.22]", "scene.in.position_min"),
        ("turn_deg = [80.0, 100.0]", "turn_deg = [100.0, 80.0]", "demonstrations.turn_deg"),
    ],
)
def test_malformed_task_file_names_file_and_field(tmp_path, old, new, field):
    p = _write_variant(tmp_path, "valve_turn", old, new)
    with pytest.raises(ConfigError) as err:
        load_task(p)
    assert err.value.field == field
    assert str(p) in str(err.value)


def test_invalid_toml_is_a_config_error(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = \n")
    with pytest.raises(ConfigError, match="TOML"):
        load_task(p)


def test_scenes_are_sampled_within_their_range_and_out_of_range_differs():
    task = load_task("valve_turn")
    rng = np.random.default_rng(0)
    for rng_name in ("in", "out"):
        r = task.scene_ranges[rng_name]
        for _ in range(20):
            scene = task.sample_scene(rng, rng_name)
            p = scene.pose("valve").translation
            assert np.all(p >= r["position_min"] - 1e-12) and np.all(p <= r["position_max"] + 1e-12)
            R = scene.pose("valve").rotation
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    with pytest.raises(InputError):
        task.sample_scene(rng, "sideways")


def test_valve_demonstrations_turn_on_the_rim_with_the_gripper_closed():
    task = load_task("valve_turn")
    rest = np.array([[0.38, -0.29, -0.13]])
    demos = task.demonstrations(4, np.random.default_rng(1), rest=rest)
    r = float(task.object["radius"])
    for d in demos:
        X = d.frame_states(1)[:, :3]  # in the valve frame
        closed = d.grip > 0.5
        assert closed.sum() * d.dt > 2.0  # grasp hold + turn last > 2 s
        # while the gripper is closed the hand is on the rim (radius r at the handle's height)
        radius = np.hypot(X[closed, 0], X[closed, 1])
        assert np.max(np.abs(radius - r)) < 0.003  # 3 mm: the demonstration noise is 0.5 mm
        angle = np.unwrap(np.arctan2(X[closed, 1], X[closed, 0]))
        turned = math.degrees(angle[-1] - angle[0])
        assert 80.0 - 2 <= turned <= 100.0 + 2
        # starts and ends near the rest pose, at rest
        assert np.linalg.norm(d.positions[0] - rest[0]) < 0.06
        assert np.linalg.norm(d.velocities[0]) < 1e-9 and np.linalg.norm(d.velocities[-1]) < 1e-9


def test_demonstrations_vary_in_speed_and_start():
    task = load_task("bimanual_reach")
    rest = np.array([[0.38, 0.29, -0.13], [0.38, -0.29, -0.13]])
    demos = task.demonstrations(6, np.random.default_rng(2), rest=rest)
    durations = np.array([d.t[-1] for d in demos])
    assert durations.max() / durations.min() > 1.15
    starts = np.stack([d.positions[0] for d in demos])
    assert starts.std(axis=0).max() > 0.005
    assert all(d.states.shape[1] == 12 for d in demos)  # two hands: D = 6, [x; ẋ]


# issue 17, classes 6 and 7: values of the wrong type or range, misspelt keys, non-UTF-8 files


@pytest.mark.parametrize(
    "old, new, field, words",
    [
        ("horizon = 200", "horizon = 0.4", "model.horizon", "integer"),
        ("count = 8", "count = 2.9", "demonstrations.count", "integer"),
        ("noise = 0.002                # [m] white", "noise = -0.002  #", "operator.noise", ">= 0"),
        ("noise = 0.002                # [m] white", 'noise = "loud"  #', "operator.noise", ">= 0"),
        ("speed = [0.9, 1.1]", "speed = [0.0, 0.0]", "operator.speed", "0 < low"),
        ("speed = [0.9, 1.1]", "speed = [1.1, 0.9]", "operator.speed", "0 < low"),
        ("min_rate = 0.2", "min_rate = 50", "model.min_rate", "(0, 1]"),
        ("dropouts = [[3.0, 5.0]]", "dropouts = [[5.0, 3.0]]", "conditions.dropout.dropouts", "start < end"),
        ('out_of_range = { scene = "out" }', 'out_of_range = { scene = "far" }', "conditions.out_of_range.scene", "'in' or 'out'"),
        ("other_intent = { turn_deg = 120.0,", 'other_intent = { turn_deg = "a lot",', "conditions.other_intent.turn_deg", "angle"),
    ],
)
def test_a_value_of_the_wrong_type_or_range_is_an_error_where_it_enters(tmp_path, old, new, field, words):
    p = _write_variant(tmp_path, "valve_turn", old, new)
    with pytest.raises(ConfigError) as err:
        load_task(p)
    assert (err.value.path, err.value.field) == (str(p), field)
    assert words in err.value.problem


@pytest.mark.parametrize(
    "name, old, new, field, closest",
    [
        ("valve_turn", "stiction = 0.6", "sticton = 0.6", "object.sticton", "stiction"),
        ("valve_turn", "ramp_time = 0.5", "ramptime = 0.5", "sharing.ramptime", "ramp_time"),
        ("valve_turn", "[success]", "[sucess]", "sucess", "success"),
        ("valve_turn", "tremor = 0.002 ", "tremmor = 0.002 ", "operator.tremmor", "tremor"),
        ("valve_turn", "dropout = { dropouts", "dropout = { dropout", "conditions.dropout.dropout", "dropouts"),
        ("valve_turn", "yaw_deg = [-15.0, 15.0]", "yaw = [-15.0, 15.0]", "scene.in.yaw", "yaw_deg"),
        ("bimanual_reach", "handle_offset = 0.21", "handle_ofset = 0.21", "object.handle_ofset", "handle_offset"),
    ],
)
def test_a_misspelt_task_key_is_rejected_with_the_closest_valid_name(tmp_path, name, old, new, field, closest):
    p = _write_variant(tmp_path, name, old, new)
    with pytest.raises(ConfigError) as err:
        load_task(p)
    assert err.value.field == field
    assert f"did you mean {closest!r}" in err.value.problem


def test_a_task_file_that_is_not_utf8_is_an_error_naming_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_bytes(b'name = "\xff"\n')
    with pytest.raises(ConfigError) as err:
        load_task(p)
    assert (err.value.path, err.value.field) == (str(p), "<file>")


# issue 17, class 4: a scene the robot cannot reach is refused before the run, with the reason


def _far_valve(tmp_path, x: float):
    text = (tasks_dir() / "valve_turn.toml").read_text()
    text = text.replace("position_min = [0.44, -0.22, -0.12]", f"position_min = [{x}, -0.22, -0.12]", 1)
    text = text.replace("position_max = [0.52, -0.12, -0.04]", f"position_max = [{x}, -0.12, -0.04]", 1)
    p = tmp_path / "far_valve.toml"
    p.write_text(text)
    return load_task(p)


@pytest.mark.parametrize("name", ["valve_turn", "bimanual_reach"])
def test_the_shipped_scenes_in_and_out_of_range_are_reachable(name):
    task = load_task(name)
    rng = np.random.default_rng(1)
    for r in ("in", "out"):
        for _ in range(5):
            assert task.unreachable(task.sample_scene(rng, r)) is None


@pytest.mark.parametrize("x, words", [(1.3, "cannot reach"), (1.0, "against gravity alone")])
def test_a_scene_out_of_reach_is_refused_when_sampled_with_the_reason(tmp_path, x, words):
    from teleassist.scenarios.runner import fit_model, run_trial

    task = _far_valve(tmp_path, x)
    with pytest.raises(ConfigError) as err:
        run_trial(task, "shared", 0, model=fit_model(load_task("valve_turn")))
    assert (err.value.path, err.value.field) == (str(task.source), "scene.in")
    assert "out of the robot's reach" in err.value.problem and words in err.value.problem


def test_an_unreachable_scene_run_anyway_ends_with_every_joint_inside_its_limits(tmp_path):
    from teleassist.robot import load_robot
    from teleassist.scenarios.runner import fit_model, run_trial

    robot = load_robot("talos_upper")
    task = _far_valve(tmp_path, 1.3)
    trial = run_trial(task, "autonomous", 0, model=fit_model(load_task("valve_turn")), duration=1.0, check_reach=False)
    q = trial.log["q"]
    assert np.all(q <= robot.q_max + 1e-9) and np.all(q >= robot.q_min - 1e-9)
    assert not trial.metrics["success"]
