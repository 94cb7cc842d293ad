"""Shared fixtures.

``pbdlib_data`` is the directory of pbdlib's demonstration files (``../shared/data/pbdlib`` next to the
repository, or the directory in the environment variable ``TELEASSIST_PBDLIB_DATA``). Tests that use it
skip, with the reason, when it is absent: the rest of the suite must not need it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PBDLIB_ENV = "TELEASSIST_PBDLIB_DATA"


def pbdlib_data_dir() -> Path:
    """Where pbdlib's data is expected (it may not exist)."""
    env = os.environ.get(PBDLIB_ENV)
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data" / "pbdlib"


def pbdlib_file(name: str) -> Path:
    """Path of one pbdlib data file, or skip the calling test with the reason."""
    path = pbdlib_data_dir() / name
    if not path.is_file():
        pytest.skip(f"pbdlib data file {path} is absent (set {PBDLIB_ENV} to its directory)")
    return path


@pytest.fixture(scope="session")
def pbdlib_data() -> Path:
    """The pbdlib data directory; skips the test when it is absent."""
    path = pbdlib_data_dir()
    if not path.is_dir():
        pytest.skip(f"pbdlib data directory {path} is absent (set {PBDLIB_ENV} to it)")
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    """A fixed-seed generator, so every test is deterministic."""
    return np.random.default_rng(20261213)


# -- the robot, the tasks and the valve's model, built once per test module (tests may change them) --


@pytest.fixture(scope="module")
def talos():
    """Talos's upper body on a fixed base (``robots/talos_upper.toml``)."""
    from teleassist.robot import load_robot

    return load_robot("talos_upper")


@pytest.fixture(scope="module")
def valve():
    from teleassist.scenarios import load_task

    return load_task("valve_turn")


@pytest.fixture(scope="module")
def bimanual():
    from teleassist.scenarios import load_task

    return load_task("bimanual_reach")


@pytest.fixture(scope="module")
def valve_model(valve):
    """The valve task's model, learnt from its demonstrations."""
    from teleassist.scenarios.runner import fit_model

    return fit_model(valve)


@pytest.fixture
def late_internal():
    """``late_internal(robot)``: a controller class (gravity compensation) whose output gains an internal
    array, ``late``, from t = 0.15 s: for the recorder's tests of a log whose columns appear after a
    chunk has gone to disk (NaN before them)."""
    from teleassist.sim.controllers import GravityCompensation

    def make(robot):
        class Late:
            def __init__(self):
                self.g = GravityCompensation(robot)

            def step(self, t, obs, cmd):
                out = self.g.step(t, obs, cmd)
                if t >= 0.15:
                    out.internals["late"] = np.array([t, 2 * t])
                return out

        return Late

    return make
