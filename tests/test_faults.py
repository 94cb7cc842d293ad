"""Nothing lost, nothing crashes (issue 17): logs and the command line under faults.

The issue's classes and where each is tested:

1. a robot that cannot move its hands: ``test_robot_config.py`` (``test_locking_every_joint_...``,
   ``test_a_hand_its_free_joints_cannot_place_...``);
2. hostile UDP datagrams and 3. a poisoned clock offset: ``test_operators.py`` (``test_udp_parser_fuzz_...``,
   ``test_one_stale_or_future_first_stamp_...``, ``test_a_sender_clock_that_jumps_back_...``);
4. joint limits: ``test_qpid.py``, ``test_sim_world.py`` (what is covered is in the closing note);
5. logs (atomic save, kill and full disk during a save, SIGINT/SIGTERM, --out, no overwrite, bounded
   memory), 6. one-line errors, 8. the end-of-run line and exit code: here;
7. misspelt keys and values of the wrong type: ``test_robot_config.py``, ``test_tasks.py`` and here
   (the command-line options).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from teleassist.assistant import TaskModel
from teleassist.cli import main
from teleassist.errors import InputError
from teleassist.robot import load_robot
from teleassist.sim import Log, ScriptedOperator, Waypoint, World, run

STEM = "valve_turn_shared_nominal_seed0"


def _log(n: int = 50, value: float = 1.0) -> Log:
    return Log.from_arrays(t=np.arange(n) * 1e-3, q=np.full((n, 4), value), header={"run": value})


# ---------------------------------------------------------------------------------------------
# 5. logs: atomic save, kill and full disk during a save


def test_a_kill_during_the_save_leaves_the_previous_log_intact(tmp_path):
    path = tmp_path / "run.npz"
    _log(value=1.0).save(path)
    script = textwrap.dedent(
        f"""
        import os, signal
        import numpy as np
        from numpy.lib import format as fmt
        from teleassist.sim import Log
        real = fmt.write_array
        def write_then_die(fp, array, *a, **k):
            fp.write(b"x" * 1000)  # part of the new file is on its way to the disk...
            os.kill(os.getpid(), signal.SIGKILL)  # ...when the process is killed
        fmt.write_array = write_then_die
        n = 200_000
        Log.from_arrays(t=np.arange(n) * 1e-3, q=np.full((n, 4), 2.0), header={{"run": 2.0}}).save({str(path)!r})
        """
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=300)
    assert r.returncode == -signal.SIGKILL
    old = Log.load(path)  # the previous log, whole
    assert old.header["run"] == 1.0 and old.equal(_log(value=1.0))


def test_a_full_disk_during_the_save_leaves_the_previous_log_and_no_temporary_file(tmp_path, monkeypatch):
    # a real full disk needs a small filesystem (a root-only mount, which CI lacks): the write error
    # the kernel gives then, ENOSPC, is raised by a patched writer instead
    from numpy.lib import format as fmt

    path = tmp_path / "run.npz"
    _log(value=1.0).save(path)

    def disk_full(fp, array, *a, **k):
        fp.write(b"x" * 100)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(fmt, "write_array", disk_full)
    with pytest.raises(OSError) as info:
        _log(value=2.0).save(path)
    assert info.value.errno == errno.ENOSPC
    monkeypatch.undo()
    assert Log.load(path).equal(_log(value=1.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage", "one array"])
@pytest.mark.parametrize("kind", ["log", "model", "demonstrations"])
def test_a_damaged_file_is_one_input_error_naming_it(tmp_path, damage, kind):
    from teleassist.assistant import TaskModel
    from teleassist.scenarios import load_task
    from teleassist.scenarios.demofile import load_demonstrations

    good = _log(2000).save(tmp_path / "good.npz")
    bad = tmp_path / "bad.npz"
    if damage == "empty":
        bad.write_bytes(b"")
    elif damage == "truncated":
        bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif damage == "garbage":
        bad.write_bytes(os.urandom(4096))
    else:
        np.save(bad.with_suffix(".npy"), np.zeros(3))
        bad.with_suffix(".npy").rename(bad)
    read = {
        "log": Log.load,
        "model": TaskModel.load,
        "demonstrations": lambda p: load_demonstrations(p, load_task("valve_turn")),
    }[kind]
    with pytest.raises(InputError, match=str(bad)):
        read(bad)


def test_a_log_whose_time_runs_backwards_is_refused(tmp_path):
    t = np.arange(10) * 1e-3
    t[6] = t[2]
    path = Log.from_arrays(t=t, q=np.zeros((10, 2))).save(tmp_path / "edited.npz")
    with pytest.raises(InputError, match="strictly increasing"):
        Log.load(path)


# ---------------------------------------------------------------------------------------------
# 5. bounded memory: a long run streams its arrays to disk in chunks


def test_a_run_longer_than_the_memory_chunk_spills_to_disk_and_gives_the_same_log(tmp_path, monkeypatch, late_internal):
    import importlib

    run_module = importlib.import_module("teleassist.sim.run")

    robot = load_robot("talos_upper")
    start = World(robot).observe().hand_pos[1]

    Late = late_internal(robot)  # an internal that appears only after the first chunk went to disk

    def one_run(chunk, spill):
        monkeypatch.setattr(run_module._Recorder, "CHUNK", chunk)
        op = ScriptedOperator({"right": [Waypoint(start + [0.02, 0, 0], 0.1)]}, start={"right": start}, dropouts=[(0.05, 0.12)])
        return run(World(robot), Late(), op, 0.25, seed=0, spill_dir=str(spill))

    in_memory = one_run(10_000, tmp_path)
    spilled = one_run(64, tmp_path)  # 250 ticks: three spills and a remainder
    assert len(spilled) == 250 and spilled.header["n_ticks"] == 250
    assert spilled.equal(in_memory)
    assert isinstance(spilled["q"].base, np.memmap)  # on disk, not in memory
    assert np.all(np.isnan(spilled["late"][:150])) and np.allclose(spilled["late"][150:, 0], spilled["t"][150:])
    assert list(tmp_path.iterdir()) == []  # the spill files are unlinked (the maps keep them)
    out = spilled.save(tmp_path / "long.npz")
    assert Log.load(out).equal(in_memory)


# ---------------------------------------------------------------------------------------------
# 5. the command line: --out checked first, SIGINT/SIGTERM save the partial run, no silent overwrite


def _signal_at(monkeypatch, t_signal: float, signum: int):
    from teleassist.scenarios import runner

    real = runner.AssistantController.step

    def step(self, t, observation, command):
        if abs(t - t_signal) < 5e-4:
            os.kill(os.getpid(), signum)  # what Ctrl-C (SIGINT) or `kill` (SIGTERM) does
        return real(self, t, observation, command)

    monkeypatch.setattr(runner.AssistantController, "step", step)


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_the_run_saves_the_partial_log_marked_interrupted(tmp_path, monkeypatch, capsys, signum, code):
    # the handlers as this process had them: SIG_IGN when the suite runs in the background (nohup,
    # `&` in a script), Python's default_int_handler otherwise; the run must put them back as they were
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    _signal_at(monkeypatch, 0.2, signum)
    rc = main(["run", "valve_turn", "--duration", "5", "--out", str(tmp_path)])
    assert rc == code
    log = Log.load(tmp_path / f"{STEM}.npz")
    name = signal.Signals(signum).name
    assert log.header["interrupted"] == name and log.header["stop_reason"] == f"interrupted ({name})"
    assert abs(log["t"][-1] - 0.2) < 1e-9  # every tick up to the signal, none after
    assert f"INTERRUPTED by {name}" in capsys.readouterr().out
    assert all(signal.getsignal(s) is h for s, h in before.items())  # handlers restored


def test_an_unwritable_out_is_refused_before_the_run(tmp_path, monkeypatch, capsys):
    from teleassist.scenarios import runner

    monkeypatch.setattr(runner, "run_trial", lambda *a, **k: pytest.fail("the run started"))
    (tmp_path / "a_file").write_text("")
    assert main(["run", "valve_turn", "--out", str(tmp_path / "a_file" / "runs")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "cannot write" in err[0]


def test_a_second_run_keeps_the_first_under_a_numbered_name_and_force_overwrites(tmp_path, capsys):
    args = ["run", "valve_turn", "--duration", "0.05", "--out", str(tmp_path)]
    assert main(args) == 0
    first = Log.load(tmp_path / f"{STEM}.npz")
    assert main(args + ["--seed", "0"]) == 0
    assert f"previous run kept as {STEM}.1.*" in capsys.readouterr().out
    assert Log.load(tmp_path / f"{STEM}.1.npz").equal(first, ignore_header=("wall_time",))
    assert (tmp_path / f"{STEM}.1_metrics.json").is_file() and (tmp_path / f"{STEM}.npz").is_file()
    assert main(args + ["--force"]) == 0
    assert not (tmp_path / f"{STEM}.2.npz").exists()


# ---------------------------------------------------------------------------------------------
# 6 and 7. one-line errors for bad command lines and damaged inputs


@pytest.mark.parametrize(
    "argv, words",
    [
        (["run", "valve_turn", "--operator", "udp:99999"], "0 (any free one) to 65535"),
        (["run", "valve_turn", "--operator", "udp:-1"], "0 (any free one) to 65535"),
        (["run", "valve_turn", "--operator", "recorded:{bad}"], "not a readable log"),
        (["run", "valve_turn", "--model", "{bad}"], "not a readable model"),
        (["replay", "{bad}"], "not a readable log"),
        (["fit", "valve_turn", "--demos", "{bad}"], "not a readable demonstrations file"),
        (["fit", "valve_turn", "--demos"], "at least one"),
        (["bench", "--only", "nosuch"], "unknown benchmark 'nosuch'"),
        (["run", "valve_turn", "--condition", "rainy"], "unknown 'rainy'"),
        (["run", "{nonutf8}"], "not UTF-8"),
    ],
)
def test_a_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, words):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    nonutf8 = tmp_path / "task.toml"
    nonutf8.write_bytes(b'name = "\xff"\n')
    argv = [a.format(bad=bad, nonutf8=nonutf8) for a in argv]
    assert main(argv) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("teleassist: error:") and words in err[0]


@pytest.mark.parametrize(
    "argv, words",
    [
        (["run", "valve_turn", "--duration", "0.0001"], "at least one control tick"),
        (["evaluate", "valve_turn", "--seeds", "0"], "at least 1"),
        (["evaluate", "valve_turn", "--seeds", "2.5"], "whole number"),
    ],
)
def test_an_option_out_of_range_is_a_usage_error(capsys, argv, words):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2 and words in capsys.readouterr().err


def test_tasks_lists_every_task_even_when_one_file_is_not_utf8(tmp_path, monkeypatch, capsys):
    from teleassist.scenarios import tasks_dir

    for name in ("valve_turn", "bimanual_reach"):
        (tmp_path / f"{name}.toml").write_text((tasks_dir() / f"{name}.toml").read_text())
    (tmp_path / "a_broken.toml").write_bytes(b"\xff\xfe")
    monkeypatch.setenv("TELEASSIST_TASKS", str(tmp_path))
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "a_broken" in out and "not UTF-8" in out and "valve_turn" in out and "bimanual_reach" in out


# ---------------------------------------------------------------------------------------------
# 8. the end-of-run line says what matters, and a run that mostly fell back is a failure


def test_a_run_that_mostly_fell_back_exits_non_zero_and_says_how_often(tmp_path, monkeypatch, capsys):
    from teleassist.robot import solvers

    monkeypatch.setattr(solvers.DAQPBackend, "solve", lambda self, *a: (None, False, "injected failure"))
    assert main(["run", "valve_turn", "--duration", "0.1", "--out", str(tmp_path)]) == 3
    captured = capsys.readouterr()
    assert "QP fallbacks 100 of 100 ticks" in captured.out
    assert "fell back" in captured.err
    assert (tmp_path / f"{STEM}.npz").is_file()  # the log is still there to look at


def test_the_end_line_of_a_udp_run_gives_the_real_port_and_the_message_counts(tmp_path, capsys):
    assert main(["run", "valve_turn", "--mode", "teleop", "--operator", "udp:0", "--duration", "0.05", "--out", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    port = int(captured.err.split("UDP port ")[1].split()[0])
    assert port > 0
    # the end line (a live run prints its real-time summary after it)
    line = next(ln for ln in captured.out.strip().splitlines() if "QP fallbacks" in ln)
    assert f"UDP port {port}: 0 accepted, rejected: none" in line
    assert "real time:" in line and "QP fallbacks" in line
    assert json.loads((tmp_path / "valve_turn_teleop_nominal_seed0_metrics.json").read_text())["mode"] == "teleop"


# session 23: a damaged or hand-edited model file (`teleassist run --model`, TaskModel.load)


def _damaged_model(valve_model, tmp_path, damage: str) -> Path:
    z = dict(np.load(valve_model.save(tmp_path / "model.npz")))
    header = json.loads(str(z["header"]))
    kind, key = damage.split(":")
    if kind == "nan":
        z[key] = z[key] * np.nan
    elif kind == "neg":
        z[key] = -z[key]
    elif kind == "zero":
        z[key] = z[key] * 0.0
    elif kind == "short":
        z[key] = z[key][:-1]
    elif kind == "header0":
        header[key] = 0
    elif kind == "headernan":
        header[key] = float("nan")
    z["header"] = np.array(json.dumps(header))
    np.savez(tmp_path / "bad.npz", **z)
    return tmp_path / "bad.npz"


# on ecad187 each of these loaded: a NaN grip never closed the gripper, zero priors and replan_every 0
# ran without a word, NaN/negative time_var and dt 0 failed mid-run naming no file (ZeroDivisionError)
@pytest.mark.parametrize("damage", ["nan:grip", "nan:time_var", "neg:time_var", "nan:time_mean", "zero:priors", "short:grip",
                                    "short:time_prior", "header0:dt", "header0:horizon", "header0:replan_every",
                                    "headernan:ramp_time", "header0:operator_variance"])
def test_a_damaged_model_file_is_one_input_error_naming_the_file_and_the_field(valve_model, tmp_path, damage):
    bad = _damaged_model(valve_model, tmp_path, damage)
    field = damage.split(":")[1]
    with pytest.raises(InputError, match=rf"bad\.npz.*{field}"):
        TaskModel.load(bad)


def test_a_run_with_a_model_whose_grip_is_nan_stops_before_the_run_with_exit_2(valve_model, tmp_path, capsys):
    bad = _damaged_model(valve_model, tmp_path, "nan:grip")
    code = main(["run", "valve_turn", "--model", str(bad), "--duration", "0.01", "--out", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert code == 2 and "bad.npz" in err and "grip" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())  # nothing ran


# session 23: a scene frame given to the Assistant (README: "set_frames({...}) when perception updates the scene")


def test_a_scene_frame_that_is_not_a_rigid_pose_in_reach_is_refused_naming_it(valve_model):
    import pinocchio as pin

    from teleassist import Assistant
    from teleassist.scenarios import load_task

    robot = load_robot("talos_upper")
    scene = load_task("valve_turn").sample_scene(np.random.default_rng(0))
    R, p = scene.frames["valve"].rotation, scene.frames["valve"].translation
    taus = []
    for valve in (scene.frames["valve"], (R, p), np.vstack([np.c_[R, p], [0, 0, 0, 1]])):  # the forms the docstring names
        a = Assistant(valve_model, robot, mode="autonomous")
        a.set_frames({"robot": scene.frames["robot"], "valve": valve})  # ecad187: "p: the translation is missing" for (R, p)
        taus.append(a.step(0.0, robot.q_default, np.zeros(robot.nv)).tau)
    assert np.array_equal(taus[0], taus[1]) and np.array_equal(taus[0], taus[2])
    a = Assistant(valve_model, robot, mode="autonomous")
    # ecad187 took the first three without a word (a position model stretched, mirrored, or reaching for 1.7 km)
    for bad, words in (((2.0 * R, p), "not a rotation"), ((R @ np.diag([1.0, 1.0, -1.0]), p), "not a rotation"),
                       ((R, p + 1000.0), "from the world origin"), ((R, p * np.nan), "NaN"), (pin.SE3(0.0 * R, p), "not a rotation")):
        with pytest.raises(InputError, match=f"valve: .*{words}"):
            a.set_frames({"robot": scene.frames["robot"], "valve": bad})


# session 23: a full disk while a long run spills its log (the temporary directory, not --out)


class _FullDisk:
    """``open`` for the recorder's module: files whose writes raise ENOSPC once ``limit`` bytes were written in all."""

    def __init__(self, limit: int):
        self.left = limit

    def __call__(self, path, mode="r", *args, **kwargs):
        f = open(path, mode, *args, **kwargs)
        disk = self

        class File:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                f.close()

            def close(self):
                f.close()

            def write(self, data):
                n = memoryview(data).nbytes
                if n > disk.left:
                    part = memoryview(data).cast("B")[: disk.left]
                    f.write(part)  # a partial write, as a filling disk leaves it
                    disk.left = 0
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                disk.left -= n
                return f.write(data)

        return File()


@pytest.mark.parametrize("realtime", [False, True])
def test_a_full_disk_during_the_spill_stops_the_run_and_keeps_every_tick_recorded(tmp_path, monkeypatch, late_internal, realtime):
    """On ecad187 run() raised OSError: the whole run was lost and the spill files stayed on the full disk."""
    import importlib

    run_module = importlib.import_module("teleassist.sim.run")
    robot = load_robot("talos_upper")
    start = World(robot).observe().hand_pos[1]
    Late = late_internal(robot)

    def one_run():
        op = ScriptedOperator({"right": [Waypoint(start + [0.02, 0, 0], 0.1)]}, start={"right": start})
        return run(World(robot), Late(), op, 0.25, seed=0, spill_dir=str(tmp_path), realtime=realtime)

    reference = one_run()  # in memory (250 ticks < CHUNK)
    monkeypatch.setattr(run_module._Recorder, "CHUNK", 64)
    monkeypatch.setattr(run_module, "open", _FullDisk(150_000), raising=False)
    log = one_run()
    n = len(log)
    assert 32 <= n < 250 and log.header["n_ticks"] == n
    assert log.header["stop_reason"].startswith("log write failed") and "No space left" in log.header["log_write_error"]
    for key in reference.keys():
        if key not in ("tick_jitter", "tick_work", "device_latency"):
            assert np.array_equal(log[key], reference[key][:n], equal_nan=log[key].dtype.kind == "f"), key
    assert list(tmp_path.iterdir()) == []  # the spill files are gone: the full disk gets its space back


def test_a_full_out_at_the_end_of_the_run_saves_the_log_to_the_rescue_directory_and_says_so(tmp_path, monkeypatch, capsys):
    """On ecad187 the run was lost: "teleassist: error: [Errno 28] No space left on device", exit 2."""
    import tempfile

    out = tmp_path / "full"
    real = Log.save

    def save(self, path, *a, **k):
        if Path(path).parent == out:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, path, *a, **k)

    monkeypatch.setattr(Log, "save", save)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    code = main(["run", "valve_turn", "--duration", "0.05", "--out", str(out)])
    printed = capsys.readouterr().out
    rescued = tmp_path / "tmp" / "teleassist-rescue" / f"{STEM}.npz"
    assert code == 5 and "LOG NOT WRITTEN to --out" in printed and str(rescued) in printed
    assert len(Log.load(rescued)) == 50


# session 23: task-file values whose size or range nothing bounded (ecad187: an OOM kill, a run that
# never ended, an internal OverflowError, an error naming nothing, a silent scene)
@pytest.mark.parametrize("line, edited, field", [
    ("horizon = 200 ", "horizon = 100000000 ", "model.horizon"),  # killed for memory
    ("count = 8", "count = 100000000", "demonstrations.count"),  # ran for ever
    ("dt = 0.01 ", "dt = 1e-300 ", "demonstrations.dt"),  # "Maximum allowed size exceeded"
    ("yaw_deg = [-15.0, 15.0] ", "yaw_deg = [-1e308, 1e308] ", "scene.in.yaw_deg"),  # ran
    ("radius = 0.10 ", "radius = 1e300 ", "object.radius"),  # internal error: OverflowError
])
def test_a_task_value_out_of_any_sane_size_is_refused_at_load_naming_it(tmp_path, line, edited, field):
    from teleassist.errors import ConfigError
    from teleassist.scenarios import load_task

    text = (Path(__file__).parents[1] / "tasks" / "valve_turn.toml").read_text()
    assert text.count(line) == 1
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(line, edited))
    with pytest.raises(ConfigError, match=f"edited.toml: {field}: expected"):
        load_task(path)


# session 23: robot-file gains and saturations with no upper bound (ecad187: max_hand_acceleration 1e308
# an internal OverflowError mid-run, posture_stiffness 1e300 every tick falling back, k_max 1e300 and a
# tool point 1000 km away taken without a word)
@pytest.mark.parametrize("line, edited, field", [
    ("max_hand_acceleration = 20.0", "max_hand_acceleration = 1e308", "qp.max_hand_acceleration"),
    ("posture_stiffness = 25.0", "posture_stiffness = 1e300", "qp.posture_stiffness"),
    ("k_max = 2000.0", "k_max = 1e300", "stiffness.k_max"),
    ("tool_xyz = [0.0, 0.0, -0.10]   #", "tool_xyz = [0.0, 0.0, 1e6]   #", "hands.left.tool_xyz"),
])
def test_a_robot_gain_or_tool_point_out_of_any_sane_size_is_refused_at_load_naming_it(tmp_path, line, edited, field):
    from teleassist.errors import ConfigError

    text = (Path(__file__).parents[1] / "robots" / "talos_upper.toml").read_text()
    assert line in text
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(line, edited, 1))
    with pytest.raises(ConfigError, match=f"edited.toml: {field}: "):
        load_robot(path)
