"""The command line: what a new user types first."""

import subprocess
import sys

import numpy as np
import pytest

from teleassist.cli import main


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "teleassist.cli", *args], capture_output=True, text=True, timeout=600)


def test_robots_and_tasks_list_what_ships(capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "talos_upper" in out and "baxter" in out
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "valve_turn" in out and "bimanual_reach" in out


def test_wrong_task_name_is_one_line_and_exit_2():
    r = _cli("run", "no_such_task")
    assert r.returncode == 2
    lines = [l for l in r.stderr.strip().splitlines() if l]
    assert len(lines) == 1 and "no task called 'no_such_task'" in lines[0]
    assert "Traceback" not in r.stderr


def test_malformed_task_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text('name = "x"\nkind = "valve"\n')
    r = _cli("run", str(bad))
    assert r.returncode == 2
    lines = [l for l in r.stderr.strip().splitlines() if l]
    assert len(lines) == 1 and str(bad) in lines[0] and "robot" in lines[0]


def test_debug_shows_the_traceback():
    r = _cli("--debug", "run", "no_such_task")
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_run_writes_log_replay_and_plots(tmp_path, capsys):
    rc = main(["run", "valve_turn", "--mode", "shared", "--seed", "0", "--replay", "--plots", "--out", str(tmp_path), "--fps", "10"])
    assert rc == 0
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert "valve_turn [shared, nominal, seed 0]" in summary and str(tmp_path) in summary
    stem = "valve_turn_shared_nominal_seed0"
    log = np.load(tmp_path / f"{stem}.npz")
    assert "valve_angle" in log.files and "stiffness" in log.files
    html = (tmp_path / f"{stem}.html").read_text()
    assert "<html" in html.lower() and len(html) > 100_000
    pngs = sorted(p.name for p in (tmp_path / f"{stem}_plots").glob("*.png"))
    assert {"stiffness.png", "authority.png", "valve_angle.png"} <= set(pngs)
    assert (tmp_path / f"{stem}_metrics.json").is_file()
