"""The static replay in a real browser: Debian's chromium, headless, software WebGL (two renders)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess

import numpy as np
import pytest

from teleassist.robot import load_robot
from teleassist.viz import replay
from teleassist.viz.demo import demo_log

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
WIDTH, HEIGHT = 1280, 720
DURATION = 2.0  # [s]; the demo's right arm is furthest from its start at DURATION / 2
FOV_DEG = 75.0  # meshcat's default perspective camera (vertical field of view)


def _chromium() -> str:
    path = CHROMIUM if os.access(CHROMIUM, os.X_OK) else shutil.which("chromium")
    if not path:
        pytest.skip("Debian's chromium is not installed (/usr/bin/chromium; `apt-get install chromium`)")
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    robot = load_robot("talos_upper")
    log = demo_log(robot, duration=DURATION, dt=0.01)
    out = tmp_path_factory.mktemp("browser")
    path = replay.static_html(log, out / "replay.html", fps=20, robot=robot)
    return robot, log, path, out


def _render(chromium: str, url: str, png, profile, timeout: float) -> str:
    """One headless render into ``png``; the whole process group is gone when this returns."""
    cmd = [
        chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
        f"--user-data-dir={profile}", f"--window-size={WIDTH},{HEIGHT}", f"--screenshot={png}",
        "--virtual-time-budget=15000", url,
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        err = b"timed out"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # chromium's helpers (zygote, GPU) share its group
        except ProcessLookupError:
            pass
        proc.wait()
    return err.decode(errors="replace")[-2000:]


def _screenshot(html_path, t: float, out_dir) -> np.ndarray:
    """RGB image (H, W, 3) in [0, 1] of the replay paused at time ``t`` [s].

    Headless chromium with software WebGL now and then stalls before its screenshot; one retry with
    a fresh profile."""
    import matplotlib.image

    chromium = _chromium()
    png = out_dir / f"shot_{t:.2f}.png"
    url = f"{html_path.resolve().as_uri()}#t={t}"
    errors = []
    for attempt in range(2):
        errors.append(_render(chromium, url, png, out_dir / f"profile_{t:.2f}_{attempt}", timeout=45.0))
        if png.is_file():
            return matplotlib.image.imread(png)[..., :3]
    raise AssertionError(f"chromium wrote no screenshot of {url}: {errors!r}")


@pytest.fixture(scope="module")
def shots(run):
    robot, log, path, out = run
    return {t: _screenshot(path, t, out) for t in (0.0, DURATION / 2)}


def _camera(path):
    """Camera position and target [m] (world, z up) the page sets."""
    text = path.read_text(encoding="utf-8")
    camera = json.loads(re.search(r"var replayCamera = (\{.*?\});", text).group(1))
    return np.array(camera["position"]), np.array(camera["target"])


def _project(points, position, target):
    """Pixel (column, row) of world points for a camera at ``position`` looking at ``target``, z up."""
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = np.atleast_2d(points) - position
    x, y, z = d @ right, d @ up, d @ forward
    focal = 0.5 * HEIGHT / np.tan(np.radians(FOV_DEG) / 2)  # [px]
    return np.stack([0.5 * WIDTH + focal * x / z, 0.5 * HEIGHT - focal * y / z], axis=1)


def _robot_coloured(image):
    """Talos is white, grey and black: unsaturated pixels, unlike the blue background."""
    return (image.max(axis=2) - image.min(axis=2)) < 0.1


def test_screenshot_has_the_robot_in_the_centre(shots):
    image = shots[0.0]
    assert image.shape == (HEIGHT, WIDTH, 3)
    centre = image[HEIGHT // 4 : 3 * HEIGHT // 4, 3 * WIDTH // 8 : 5 * WIDTH // 8]
    share = _robot_coloured(centre).mean()
    assert share > 0.15, f"only {share:.1%} of the image centre is robot-coloured"
    corner = image[:80, :200]  # top-left: sky, no robot
    assert _robot_coloured(corner).mean() < 0.01


def test_two_times_differ_where_the_arm_moved(run, shots):
    robot, log, path, out = run
    a, b = shots[0.0], shots[DURATION / 2]
    changed = np.abs(a - b).max(axis=2) > 0.15
    position, target = _camera(path)
    right = robot.hands[[h.name for h in robot.hands].index("right")]
    rows = [0, int(round(DURATION / 2 / 0.01))]
    hand_px = _project(log["hand_pos"][rows, [h.name for h in robot.hands].index("right")], position, target)
    cols, rws = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    near = np.zeros_like(changed)
    for u, v in hand_px:
        near |= (cols - u) ** 2 + (rws - v) ** 2 < 90.0**2
    assert right.name == "right"
    assert changed[near].sum() > 500, f"{changed[near].sum()} changed pixels around the right hand"
    # Away from the robot (left and right thirds of the top), nothing changes but the time label.
    assert changed[: HEIGHT // 3, : WIDTH // 4].sum() == 0
    assert changed[: HEIGHT // 3, 3 * WIDTH // 4 :].sum() == 0
