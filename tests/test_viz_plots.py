"""Plots (teleassist.viz.plots): made from a log, saved as PNG images of the stated size with content."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import InputError
from teleassist.frames import Frame, StateLayout
from teleassist.learn import Demonstration, TPGMM
from teleassist.robot import load_robot
from teleassist.viz import plots
from teleassist.viz.demo import demo_log

WIDTH, HEIGHT = int(plots.FIGSIZE[0] * plots.DPI), int(plots.FIGSIZE[1] * plots.DPI)


@pytest.fixture(scope="module")
def robot():
    return load_robot("talos_upper")


@pytest.fixture(scope="module")
def log(robot):
    return demo_log(robot, duration=2.0, dt=0.01)


def _image(path):
    image = matplotlib.image.imread(path)
    return image[..., :3]


def _assert_figure(path):
    image = _image(path)
    assert image.shape == (HEIGHT, WIDTH, 3)
    assert image.std() > 0.05, f"{path.name} looks blank (pixel std {image.std():.3f})"
    # Ink: a figure is mostly white paper; at least 1 % of the pixels are drawn.
    assert (image.min(axis=2) < 0.8).mean() > 0.01


def test_plot_log_makes_every_plot_the_log_has_data_for(log, tmp_path):
    paths = plots.plot_log(log, tmp_path)
    assert sorted(p.name for p in paths) == ["authority.png", "plan.png", "stiffness.png", "valve_angle.png"]
    for path in paths:
        _assert_figure(path)


def test_plot_log_skips_what_the_log_lacks(log, tmp_path):
    arrays = {"t": log["t"], "q": log["q"], "stiffness": log["stiffness"]}
    paths = plots.plot_log(arrays, tmp_path)
    assert [p.name for p in paths] == ["stiffness.png"]


def test_authority_plot_shades_the_dropout(log, tmp_path):
    path = plots.plot_authority(log["t"], log["authority"], tmp_path / "a.png", link_up=log["link_up"])
    image = _image(path)
    # The shaded span is grey paper: count grey columns at mid height, inside the axes.
    row = image[HEIGHT // 2]
    grey = (np.abs(row - 0.85).max(axis=1) < 0.05)
    down = ~log["link_up"]
    expected_share = down.mean()  # the dropout's share of the time axis
    axes_width = 0.8 * WIDTH  # roughly: the axes span most of the figure
    assert grey.sum() == pytest.approx(expected_share * axes_width, rel=0.25)


def test_stiffness_plot_needs_a_3x3_per_hand(tmp_path):
    with pytest.raises(InputError, match="stiffness"):
        plots.plot_stiffness(np.arange(4.0), np.ones((4, 3, 3)), tmp_path / "k.png")


def test_plan_refuses_mismatched_std(log, tmp_path):
    with pytest.raises(InputError, match="std"):
        plots.plot_plan(log["t"], log["plan_mean"], log["plan_std"][:, :1], tmp_path / "p.png")


def test_valve_plot_refuses_nan_angles(tmp_path):
    with pytest.raises(InputError, match="angle"):
        plots.plot_valve(np.arange(3.0), np.array([0.0, np.nan, 1.0]), tmp_path / "v.png")


def _demos(n_demos=4, T=60, seed=0):
    """Point-to-point reaches in 2-D, from the robot frame (origin) to an object frame that moves."""
    rng = np.random.default_rng(seed)
    layout = StateLayout(1, 2, 2)
    demos = []
    for m in range(n_demos):
        angle = rng.uniform(-0.6, 0.6)
        goal = np.array([0.5, 0.0]) + rng.uniform(-0.1, 0.1, 2)
        R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        s = np.linspace(0, 1, T)[:, None]
        x = (1 - s) * np.zeros(2) + s * goal + 0.03 * np.sin(np.pi * s) * np.array([0.0, 1.0])
        frames = [Frame(np.eye(2), np.zeros(2), name="robot"), Frame(R, goal, name="object")]
        demos.append(Demonstration.from_positions(np.linspace(0, 1, T), x, frames, layout=layout, name=f"d{m}"))
    return demos


def test_demonstrations_plot_with_a_fitted_tpgmm(tmp_path):
    demos = _demos()
    model = TPGMM(n_components=3).fit(demos)
    path = plots.plot_demonstrations(demos, tmp_path / "demos.png", model=model, frame_names=["robot", "object"])
    _assert_figure(path)


def test_demonstrations_plot_from_arrays(tmp_path):
    rng = np.random.default_rng(1)
    P, M, T, d, K = 2, 3, 40, 4, 2
    X = np.cumsum(rng.normal(scale=0.01, size=(P, M, T, d)), axis=2)
    means = rng.normal(scale=0.05, size=(P, K, d))
    covariances = np.broadcast_to(0.001 * np.eye(d), (P, K, d, d))
    path = plots.plot_demonstrations(X, tmp_path / "d.png", means=means, covariances=covariances)
    _assert_figure(path)


def test_demonstrations_plot_refuses_a_model_with_other_frames(tmp_path):
    X = np.zeros((2, 1, 5, 4))
    with pytest.raises(InputError, match="frames"):
        plots.plot_demonstrations(X, tmp_path / "d.png", means=np.zeros((3, 2, 4)), covariances=np.zeros((3, 2, 4, 4)))


def test_ellipse_is_the_two_sigma_contour():
    cov = pin.utils.rotate("z", 0.4)[:2, :2] @ np.diag([0.04, 0.01]) @ pin.utils.rotate("z", 0.4)[:2, :2].T
    ell = plots._covariance_ellipse(np.zeros(2), cov, n_sigma=2.0)
    assert ell.width == pytest.approx(2 * 2 * 0.2, rel=1e-9)  # major axis: 2 * 2 sigma, sigma = 0.2 m
    assert ell.height == pytest.approx(2 * 2 * 0.1, rel=1e-9)
    assert ell.angle == pytest.approx(np.degrees(0.4), abs=1e-6) or ell.angle == pytest.approx(np.degrees(0.4) - 180, abs=1e-6)
