"""Live meshcat view (teleassist.viz.replay.LiveViewer): the server process never outlives the block."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.errors import InputError
from teleassist.robot import load_robot
from teleassist.viz.demo import demo_valve
from teleassist.viz.replay import LiveViewer


@pytest.fixture(scope="module")
def robot():
    return load_robot("talos_upper")


def test_server_runs_inside_the_block_and_is_stopped_after(robot):
    with LiveViewer(robot, [demo_valve()], rate=1000.0) as live:
        proc = live.server_process
        assert proc is not None and proc.poll() is None
        assert live.url.startswith("http://127.0.0.1:")
        assert live.update({"q": robot.q_default, "objects_q": [np.array([0.3])]}) is True
    assert proc.poll() is not None
    assert live.server_process is None


def test_server_is_stopped_when_the_block_raises(robot):
    with pytest.raises(RuntimeError, match="boom"):
        with LiveViewer(robot) as live:
            proc = live.server_process
            raise RuntimeError("boom")
    assert proc.poll() is not None


def test_server_is_stopped_on_ctrl_c(robot):
    with pytest.raises(KeyboardInterrupt):
        with LiveViewer(robot) as live:
            proc = live.server_process
            raise KeyboardInterrupt
    assert proc.poll() is not None


def test_updates_faster_than_the_rate_are_dropped(robot):
    with LiveViewer(robot, rate=0.01) as live:  # at most one update per 100 s
        assert live.update({"q": robot.q_default}) is True
        assert live.update({"q": robot.q_default}) is False
        assert live.update({"q": robot.q_default}, force=True) is True
        assert live.n_updates == 2


def test_update_outside_the_block_is_refused(robot):
    live = LiveViewer(robot)
    with pytest.raises(InputError, match="with"):
        live.update({"q": robot.q_default})


def test_rate_must_be_positive(robot):
    with pytest.raises(InputError, match="rate"):
        LiveViewer(robot, rate=0.0)


def test_update_takes_a_simulator_observation(robot):
    from teleassist.sim import World

    valve = demo_valve()
    world = World(robot, [valve])
    with LiveViewer(robot, [valve], rate=1000.0) as live:
        assert live.update(world.observe()) is True
        assert live.n_updates == 1
