"""Tasks with options: the loader, the posterior over the options (goal inference), one closed loop.

Tolerances are stated where they are asserted; the evaluation over seeds is
``teleassist evaluate valve_options`` / ``box_options`` (numbers in the issue-12 options note).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from teleassist.assistant.options import OptionPosterior
from teleassist.errors import ConfigError
from teleassist.scenarios import load_task
from teleassist.scenarios.task import tasks_dir

DT = 1e-3


class _FakeGMM:
    """A TP-GMM stand-in: components already in the world (``in_world`` ignores the frames)."""

    def __init__(self, means: np.ndarray, std: float) -> None:
        K, D = means.shape
        self.means = np.hstack([means, np.zeros((K, D))])
        self.covs = np.tile(np.eye(2 * D) * std**2, (K, 1, 1))

    def in_world(self, frames):
        return self.means, self.covs


class _FakeModel:
    def __init__(self, means: np.ndarray, times: np.ndarray, std: float = 0.01) -> None:
        self.hands = ("right",)
        self.time_mean = times
        self.tpgmm = _FakeGMM(means, std)


def _two_options():
    """Option A goes up (+z) after a shared approach, option B down (−z): 11 components each, the
    first 5 (φ < 0.45) the same for both (a shared approach and grasp)."""
    times = np.linspace(0.05, 0.95, 11)
    shared = np.stack([np.array([0.4 - 0.04 * k, -0.2, -0.1]) for k in range(5)])
    turn = np.array([0.0, 0.0, 1.0])
    last = shared[-1]
    up = np.stack([last + 0.02 * (k + 1) * turn for k in range(6)])
    down = np.stack([last - 0.02 * (k + 1) * turn for k in range(6)])
    A = _FakeModel(np.vstack([shared, up]), times)
    B = _FakeModel(np.vstack([shared, down]), times)
    return A, B, times, shared, up, down


def _posterior(prior=None, evidence="direction"):
    A, B, times, shared, up, down = _two_options()
    post = OptionPosterior([A, B], prior, DT, evidence=evidence)
    post.set_frames([])
    return post, times, shared, up, down


def _drive(post, path: np.ndarray, phases: np.ndarray, noise: float, rng, hands: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Feed commanded positions along ``path`` (T, 3) at ``phases`` (T,) with white noise [m] on the
    positions (and its finite difference on the device's velocity, so tremor-like: 2 mm per tick is
    ~2.8 m/s of raw velocity noise); the hands follow the command unless ``hands`` (T, 3) is given
    (an indexed device: it moves by the command minus the hands)."""
    p = np.empty((path.shape[0], post.n))
    active = np.empty(path.shape[0], int)
    prev_n = np.zeros(3)
    dev = path if hands is None else path - hands  # the device moves by the command's part the hand does not
    for i, (x, ph) in enumerate(zip(path, phases)):
        n = rng.normal(0.0, noise, 3)
        v = (dev[min(i + 1, len(path) - 1)] - dev[max(i - 1, 0)]) / (2 * DT) + (n - prev_n) / DT
        prev_n = n
        p[i] = post.update(x + n, ph, velocity=v, hands=x if hands is None else hands[i])
        active[i] = post.active
    return p, active


def _segment(a: np.ndarray, b: np.ndarray, T: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, T)[:, None]
    return a[None] + s * (b - a)[None]


@pytest.mark.parametrize("evidence", ["direction", "position"])
def test_posterior_picks_each_option_from_its_motion(evidence):
    """A's motion (up after the shared part) gives p(A) ≥ 0.9 and A active within 0.5 s of the
    first move away from the shared components; B's motion the same for B. The shared part (1 s
    along the common components, 2 mm noise) leaves the posterior at the prior within 0.05."""
    for which, target in ((0, "up"), (1, "down")):
        post, times, shared, up, down = _posterior(evidence=evidence)
        rng = np.random.default_rng(which)
        approach = _segment(shared[0], shared[-1], 1000)
        p, _ = _drive(post, approach, np.linspace(0.05, 0.45, 1000), 0.002, rng)
        assert np.max(np.abs(p[:, 0] - 0.5)) <= 0.05, "the shared motion must not decide"
        end = (up if target == "up" else down)[-1]
        turn = _segment(shared[-1], end, 1500)  # 0.12 m in 1.5 s
        p, active = _drive(post, turn, np.linspace(0.45, 0.95, 1500), 0.002, rng)
        decided = np.flatnonzero(p[:, which] >= 0.9)
        assert decided.size and decided[0] * DT <= 0.5, f"option {which}: p ≥ 0.9 after {decided[:1] * DT} s"
        assert active[-1] == which and p[-1, which] >= 0.98


@pytest.mark.parametrize("evidence", ["direction", "position"])
def test_posterior_changes_its_mind_and_ignores_no_input(evidence):
    """Decided for A, then B's motion: B within 0.5 s (the 1 % floor bounds the evidence needed);
    ticks without input (clutch released, link down) leave the posterior as it was (exactly)."""
    post, times, shared, up, down = _posterior(evidence=evidence)
    rng = np.random.default_rng(3)
    _drive(post, _segment(shared[-1], up[2], 500), np.full(500, 0.6), 0.002, rng)
    assert post.active == 0 and post.p[0] >= 0.98
    assert post.p.min() >= 0.0099  # the floor
    before = post.p.copy()
    for _ in range(2000):
        post.update(None, 0.6)
    assert np.array_equal(post.p, before) and post.active == 0
    p, active = _drive(post, _segment(shared[-1], down[2], 500), np.full(500, 0.6), 0.002, rng)
    switched = np.flatnonzero(active == 1)
    assert switched.size and switched[0] * DT <= 0.5


def _box_like_options():
    """Two options lifting the hand 8 cm and carrying it 10 cm to +y (A) or −y (B) after a shared
    approach (components every 0.1 of phase; the shared ones up to φ = 0.4)."""
    times = np.linspace(0.0, 0.9, 10)
    shared = np.stack([np.array([0.4, 0.0, -0.1 + 0.0 * k]) - np.array([0.03 * (4 - k), 0.0, 0.0]) for k in range(5)])
    grasp = shared[-1]
    ends = []
    for side in (1.0, -1.0):
        s = np.linspace(0.2, 1.0, 5)[:, None]
        ends.append(np.vstack([shared, grasp + s * np.array([0.0, 0.10 * side, 0.08])]))
    A, B = (_FakeModel(e, times) for e in ends)
    post = OptionPosterior([A, B], None, DT, evidence="direction")
    post.set_frames([])
    return post, grasp, ends


@pytest.mark.parametrize("evidence", ["direction", "position"])
def test_direction_evidence_reads_the_correction_not_where_the_robot_is(evidence):
    """The robot carries the hand up and to +y along A's path (the prior's option) at ~0.2 m/s
    while the operator, whose indexed command is the hand plus its own correction, pushes the
    device 4 cm towards −y (B) over 0.4 s: with direction evidence p(B) ≥ 0.9 within 0.5 s of the
    push's start. Reading the commanded positions instead, the command stays near A's path (4 cm
    beside the hand) and A is kept (p(B) < 0.5 at the end): the old likelihood fails this."""
    post, grasp, (a_path, b_path) = _box_like_options()
    post.mode = evidence
    rng = np.random.default_rng(5)
    T = 600
    hand = _segment(grasp, a_path[7], T)  # to A's third carry component in 0.6 s
    s = np.clip(np.arange(T) / 400.0, 0.0, 1.0)
    push = -0.04 * (10 * s**3 - 15 * s**4 + 6 * s**5)  # minimum jerk, 4 cm towards −y in 0.4 s
    cmd = hand + push[:, None] * np.array([0.0, 1.0, 0.0])
    p, active = _drive(post, cmd, np.linspace(0.45, 0.65, T), 0.0005, rng, hands=hand)
    decided = np.flatnonzero(p[:, 1] >= 0.9)
    if evidence == "direction":
        assert decided.size and decided[0] * DT <= 0.5, f"p(B) ≥ 0.9 after {decided[:1] * DT} s"
    else:
        assert p[-1, 1] < 0.5


def test_direction_evidence_ignores_going_back():
    """The robot has carried the hand half way along A (up and to +y); the operator, who wants A
    but thinks the robot moved on too early, pulls the device back towards the grasp (down and
    −y, as the reacting person does): that motion also points towards B, but going back explains
    it better, and p(A) stays ≥ 0.45 (within 0.05 of the prior)."""
    post, grasp, (a_path, b_path) = _box_like_options()
    rng = np.random.default_rng(9)
    T = 500
    hand = np.tile(a_path[6], (T, 1))  # 4 cm up, 5 cm to +y: φ = 0.6
    s = np.clip(np.arange(T) / 400.0, 0.0, 1.0)
    back = (grasp - a_path[6]) * 0.8
    cmd = hand + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * back[None]
    p, _ = _drive(post, cmd, np.full(T, 0.6), 0.0005, rng, hands=hand)
    assert p[:, 0].min() >= 0.45


def test_direction_evidence_ignores_a_pull_across_the_split():
    """At the grasp (φ = 0.45–0.5, the options about to split up and down) the operator pulls the
    device 5 cm back (−x, as the reacting person does after a grasp) in 0.3 s and holds it: across
    both options' directions alike, so the posterior stays within 0.05 of the prior."""
    post, times, shared, up, down = _posterior(evidence="direction")
    rng = np.random.default_rng(7)
    T = 500
    s = np.clip(np.arange(T) / 300.0, 0.0, 1.0)
    cmd = shared[-1] + (-0.05 * (10 * s**3 - 15 * s**4 + 6 * s**5))[:, None] * np.array([1.0, 0.0, 0.0])
    p, _ = _drive(post, cmd, np.linspace(0.45, 0.5, T), 0.002, rng, hands=np.tile(shared[-1], (T, 1)))
    assert np.max(np.abs(p[:, 0] - 0.5)) <= 0.05


def test_posterior_prior_and_tie_break():
    """Without evidence the active option is the prior's most likely; a tie goes to the first."""
    post, *_ = _posterior()
    assert post.active == 0 and np.allclose(post.p, 0.5)
    post, *_ = _posterior(np.array([1.0, 3.0]))
    assert post.active == 1 and np.allclose(post.p, [0.25, 0.75])


def test_option_tasks_load():
    v = load_task("valve_options")
    assert list(v.options) == ["open", "close"] and np.allclose(v.option_prior, 0.5)
    assert v.option_task("close").demo["turn_deg"] == [-100.0, -80.0]
    assert [v.wanted_option("nominal", s) for s in range(4)] == ["open", "close", "open", "close"]
    assert v.wanted_option("want_close", 0) == "close"
    b = load_task("box_options")
    assert list(b.options) == ["left", "right"] and b.option_task("right").demo["shift"] == [0.0, -0.1]
    assert not load_task("valve_turn").options and load_task("valve_turn").wanted_option() is None


def _variant(tmp_path: Path, text: str, replace: tuple[str, str] | None = None, name: str = "valve_options") -> Path:
    src = (tasks_dir() / f"{name}.toml").read_text()
    if replace is not None:
        assert replace[0] in src
        src = src.replace(*replace)
    p = tmp_path / "t.toml"
    p.write_text(src + text)
    return p


@pytest.mark.parametrize(
    "replace, extra, match",
    [
        (("[options.close]\nturn_deg = [-100.0, -80.0]\n", ""), "", r"t\.toml: options: expected at least 2 options"),
        (("turn_deg = [-100.0, -80.0]", "turn_deg = [-100.0, 80.0]"), "", r"t\.toml: options\.close\.turn_deg: expected 0 < low"),
        (("turn_deg = [-100.0, -80.0]", "turn_dg = [-100.0, -80.0]"), "", r"t\.toml: options\.close\.turn_dg: not a demonstration parameter"),
        (("turn_deg = [-100.0, -80.0]", "turn_deg = [-100.0, -80.0]\nprior = -1"), "", r"t\.toml: options\.close\.prior: expected a positive"),
        (("turn_deg = [-100.0, -80.0]", "turn_deg = [80.0, 100.0]"), "", r"t\.toml: options: two options have the same"),
        (("turn_deg = [-100.0, -80.0]", "turn_deg = [-100.0, -80.0]\ncount = 3"), "", r"t\.toml: options\.close\.count: must be the same"),
        (('want_close = { option = "close" }', 'want_close = { option = "shut" }'), "", r"t\.toml: conditions\.want_close\.option: expected one of"),
    ],
)
def test_option_loader_errors(tmp_path, replace, extra, match):
    with pytest.raises(ConfigError, match=match):
        load_task(_variant(tmp_path, extra, replace))


@pytest.mark.parametrize(
    "line, match",
    [
        (('option_evidence = "direction"', 'option_evidence = "velocity"'), r"t\.toml: model\.option_evidence: expected 'position' or 'direction'"),
        (("held_orientation_gain = 0.1", "held_orientation_gain = 0.0"), r"t\.toml: model\.held_orientation_gain: expected a fraction in \(0, 1\]"),
        (("held_orientation_gain = 0.1", "held_orientation_gain = 1.5"), r"t\.toml: model\.held_orientation_gain: expected a fraction"),
    ],
)
def test_option_model_settings_are_checked(tmp_path, line, match):
    with pytest.raises(ConfigError, match=match):
        load_task(_variant(tmp_path, "", line, "box_options"))


def test_option_model_settings_reach_the_model():
    """box_options reads the device's direction, waits 2.5 s at the split and keeps 0.1 of the
    orientation law while held; valve_options the direction and the wait with all of the law; a
    task without the keys the commanded positions, no wait, all of it."""
    b, v, p = load_task("box_options"), load_task("valve_options"), load_task("valve_turn")
    assert b.model.option_evidence == "direction" and b.model.held_orientation_gain == 0.1 and b.model.option_hold == 2.5
    assert v.model.option_evidence == "direction" and v.model.held_orientation_gain == 1.0 and v.model.option_hold == 2.5
    assert p.model.option_evidence == "position" and p.model.held_orientation_gain == 1.0 and p.model.option_hold == 0.0


def test_option_condition_without_options_is_an_error(tmp_path):
    p = _variant(tmp_path, "", ('passive = { operator = "passive" }', 'passive = { option = "open" }'), "valve_turn")
    with pytest.raises(ConfigError, match=r"t\.toml: conditions\.passive\.option: the task declares no \[options\]"):
        load_task(p)


@pytest.mark.slow
def test_closed_loop_operator_closes_the_valve():
    """Shared mode, the reacting person wants to close (−90°) while the prior's option is open:
    the posterior switches, the valve is closed within the task's 15°, and the decision comes
    within 1 s of the person's first motion towards closing. (xfail in session 4: the valve ended
    at −70°; with the direction evidence and the wait at the grasp it ends at −90.4°, decided 0.14 s
    after the person's first motion towards closing.)"""
    from teleassist.scenarios.runner import run_trial

    trial = run_trial("valve_options", "shared", 0, "want_close")
    m = trial.metrics
    assert m["option_wanted"] == "close" and m["option_chosen"] == "close"
    assert m["option_done"], m
    assert m["final_angle_deg"] < -75.0
    assert math.isfinite(m["time_to_decision"]) and m["time_to_decision"] <= 1.0 and m["option_moved"]
    # logged every tick, plotted, shown in the replay's legend
    p = np.asarray(trial.log["option_p"])
    assert p.shape == (len(trial.log), 2) and np.allclose(p.sum(axis=1), 1.0, atol=1e-9)
    from teleassist.viz.plots import plot_log
    from teleassist.viz.replay import _legend_html, scene_from_log

    import tempfile

    with tempfile.TemporaryDirectory() as d:
        assert "options.png" in {q.name for q in plot_log(trial.log, d)}
    scene = scene_from_log(trial.log)
    assert scene.option_names == ("open", "close") and 'id="replay-option"' in _legend_html(scene)


def test_option_table_counts_decisions():
    from teleassist.scenarios.runner import _aggregate, format_option_table

    base = dict(success=True, completion_time=1.0, final_error=1.0, device_path=0.0, engaged_time=0.0, submovements=0,
                authority_share=0.0, peak_force=1.0, max_torque_ratio=0.1, qp_fallbacks=0)
    trials = [
        dict(base, option_done=True, option_wanted="open", option_moved=False, time_to_decision=math.nan, decision_time=math.nan),
        dict(base, option_done=True, option_wanted="close", option_moved=True, time_to_decision=0.3, decision_time=4.0),
        dict(base, success=False, option_done=False, option_wanted="close", option_moved=True, time_to_decision=1.5, decision_time=5.0),
    ]
    row = _aggregate("valve_options", "shared", "nominal", trials)
    assert row["decisions"] == 2 and row["decided_within_1s"] == 1 and row["wanted"] == "close 2, open 1"
    assert abs(row["option_done_rate"] - 2 / 3) < 1e-12 and row["time_to_decision_max"] == 1.5
    assert "1 of 2" in format_option_table([row]) and format_option_table([_aggregate("v", "shared", "n", [base])]) == ""


class _Log(dict):
    header: dict = {}


def _box_log(dy: float, chosen: int) -> _Log:
    """A 3 s box_options log: both hands hold the box from 1 s, which rises 8 cm and moves ``dy``
    [m] sideways; the assistant's posterior ends on option ``chosen`` (0 left, 1 right)."""
    n = 3001
    t = np.arange(n) * 1e-3
    s = np.clip((t - 1.0) / 1.5, 0.0, 1.0)[:, None]
    box = np.array([0.4, 0.0, -0.1]) + s * np.array([0.0, dy, 0.08])
    p = np.zeros((n, 2))
    p[:, chosen] = 0.99
    p[:, 1 - chosen] = 0.01
    log = _Log(t=t, constraint_force=np.zeros((n, 2, 3)), tau=np.zeros((n, 16)), box_position=box,
               grasped=np.tile(t[:, None] >= 1.0, (1, 2)), option=np.full(n, float(chosen)), option_p=p,
               option_evidence=np.zeros((n, 2)))
    log.header = {"tau_max": [1.0] * 16}
    return log


def test_option_done_is_what_the_world_did_and_the_posterior_is_a_separate_metric():
    """A person who carried the box to the right place (wanted: right, the box 10 cm right) while
    the assistant's posterior ended on left (teleop: nobody acted on it): the option is done, the
    posterior did not agree. The box 4 cm short of the left place (its tolerance) is not done."""
    import pinocchio as pin

    from teleassist.scenarios.runner import option_metrics
    from teleassist.scenarios.task import Scene

    task = load_task("box_options")
    scene = Scene({"robot": pin.SE3.Identity(), "box": pin.SE3.Identity()})  # the box's axes are the world's
    m = option_metrics(task, _box_log(-0.10, chosen=0), scene, {}, "right")
    assert m["option_done"] and m["success"] and not m["option_agreed"], m
    m = option_metrics(task, _box_log(0.055, chosen=0), scene, {}, "left")
    assert not m["option_done"] and not m["success"] and m["option_agreed"] and m["reason"] == "lift"
    m = option_metrics(task, _box_log(0.10, chosen=0), scene, {}, None)  # autonomous: judged on its own choice
    assert m["option_done"] and m["option_agreed"] and m["option_chosen"] == "left"


def test_box_place_turns_with_the_box():
    """box_options' places are along the box's own axes: a box yawed by 30° has its left place
    10 cm along its y axis (−5.0, +8.66 cm in the world) and its right place opposite (to 1e-12 m);
    the keyframes end there (handles + lift + that shift)."""
    import pinocchio as pin

    from teleassist.scenarios.bimanual import handle_positions, keyframes, place_shift
    from teleassist.scenarios.task import Scene

    task = load_task("box_options")
    yaw = math.radians(30.0)
    box = pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, yaw), np.array([0.4, 0.0, -0.1]))
    scene = Scene({"robot": pin.SE3.Identity(), "box": box})
    left, right = (place_shift(task.option_task(o), scene) for o in ("left", "right"))
    assert np.allclose(left, [-0.1 * math.sin(yaw), 0.1 * math.cos(yaw)], atol=1e-12) and np.allclose(right, -left, atol=1e-12)
    kf = keyframes(task.option_task("left"), scene, np.zeros((2, 3)), np.random.default_rng(0), 1.0)
    end = handle_positions(task.option_task("left"), scene) + np.array([*left, task.demo["lift"]])
    assert np.allclose(np.asarray(kf.points)[-1], end, atol=1e-12)


def test_split_phase_and_decided():
    """The options part after their last common component (φ = 0.4 in the box-like pair: the
    first carry components are 4 cm apart, over the 2 cm tolerance; 0.41 in the up/down pair);
    ``decided`` once an option reaches 0.9."""
    post, grasp, _ = _box_like_options()
    assert abs(post.split - 0.4) < 1e-12 and not post.decided
    post2, *_ = _posterior()
    assert abs(post2.split - 0.41) < 1e-12
    post2.logp = np.log(np.array([0.91, 0.09]))
    assert post2.decided


@pytest.mark.slow
def test_closed_loop_box_the_person_gets_the_other_place():
    """Shared mode, seed 3: the reacting person wants the right place while the prior's option is
    the left one (before session 5 the assistant carried the box left: its posterior read the
    person's pull back to the grasp, made while the robot lifted, for the left place). Now the task
    waits at the grasp until one is decided, the direction evidence decides for right within 1 s of
    the person's first motion towards it, and the box ends within the 4 cm tolerance of its place."""
    from teleassist.scenarios.runner import run_trial

    m = run_trial("box_options", "shared", 3).metrics
    assert m["option_wanted"] == "right" and m["option_chosen"] == "right" and m["option_agreed"], m
    assert m["option_done"] and m["place_error"] <= 0.04, m
    assert math.isfinite(m["time_to_decision"]) and m["time_to_decision"] <= 1.0 and m["option_moved"]


def test_split_ignores_starts_fitted_apart_and_the_approach_says_nothing():
    """The options' first components 2.8 cm apart (the start's spread, fitted on different
    demonstrations; the valve's were 2.2–2.8 cm apart in half the scenes, which put the split at 0)
    before they come together: the split is still the last shared component before they part
    (φ = 0.41). An approach to the grasp aimed 45° towards A's first turn component (the goals
    beyond the split no longer count before it) leaves the posterior within 0.02 of the prior."""
    A, B, times, shared, up, down = _two_options()
    B.tpgmm.means[0, :3] += np.array([0.0, 0.028, 0.0])
    post = OptionPosterior([A, B], None, DT, evidence="direction")
    post.set_frames([])
    assert abs(post.split - 0.41) < 1e-12
    rng = np.random.default_rng(11)
    start = shared[-1] + 0.08 * np.array([1.0, 0.0, -1.0]) / math.sqrt(2.0)  # from below: along up's goals
    p, _ = _drive(post, _segment(start, shared[-1], 800), np.linspace(0.2, 0.395, 800), 0.0005, rng)
    assert np.max(np.abs(p[:, 0] - 0.5)) <= 0.02


def test_a_slip_and_tremor_at_the_split_do_not_decide_but_a_push_does():
    """At the split (φ = 0.41, the robot waiting) the hand is held still while the device shakes
    with a 2 mm, 9 Hz tremor and makes a 1 cm slip towards B and back within 0.1 s (the largest
    slip the reacting person's motor noise gives: 7 % of a 14 cm submovement): neither option
    reaches 0.9 (p(B) ≤ 0.75). Then a 3 cm minimum-jerk push towards A in 0.3 s
    decides A (p ≥ 0.9) within 0.3 s of its start."""
    post, times, shared, up, down = _posterior(evidence="direction")
    T = 1500
    tt = np.arange(T) * DT
    hand = np.tile(shared[-1], (T, 1))
    dev = 0.002 * np.sin(2 * math.pi * 9.0 * tt)[:, None] * np.array([0.0, 0.0, 1.0])
    s = np.clip((tt - 0.8) / 0.05, 0.0, 2.0)
    bump = np.where(s <= 1.0, 10 * s**3 - 15 * s**4 + 6 * s**5, 1.0 - (10 * (s - 1) ** 3 - 15 * (s - 1) ** 4 + 6 * (s - 1) ** 5))
    dev = dev - 0.01 * bump[:, None] * np.array([0.0, 0.0, 1.0])  # down: towards B, and back
    p, _ = _drive(post, hand + dev, np.full(T, 0.41), 0.0, np.random.default_rng(0), hands=hand)
    assert p.max() < 0.9 and p[:, 1].max() <= 0.75, p[:, 1].max()
    sp = np.clip(np.arange(600) / 300.0, 0.0, 1.0)
    push = 0.03 * (10 * sp**3 - 15 * sp**4 + 6 * sp**5)[:, None] * np.array([0.0, 0.0, 1.0])
    p, _ = _drive(post, np.tile(shared[-1], (600, 1)) + push, np.full(600, 0.41), 0.0, np.random.default_rng(1), hands=np.tile(shared[-1], (600, 1)))
    decided = np.flatnonzero(p[:, 0] >= 0.9)
    assert decided.size and decided[0] * DT <= 0.3, decided[:1]


def test_a_push_at_the_turns_slow_start_decides_and_a_pull_back_does_not():
    """At the split (φ = 0.41, the hands waiting at the grasp) each option's first turn component
    is only 10.5 mm away (the turn's minimum-jerk start; the valve's were 5–13 mm), its next 6 cm:
    a 3 cm minimum-jerk push down in 0.4 s (the reacting person's) decides B within 0.3 s of its
    start (with those near goals as the direction it stayed below 0.9: valve seed
    2297711745802710481 at p 0.88 until a second push 0.8 s later). A 7 cm pull back to the
    pre-grasp standoff (+x) carried 2 cm to A's side (+z) in 0.6 s, the hands held, is going
    back: p(A) stays ≤ 0.6."""
    A, B, times, shared, up, down = _two_options()
    turn = np.array([0.0, 0.0, 1.0])
    for m, sign in ((A, 1.0), (B, -1.0)):
        m.tpgmm.means[5, :3] = shared[-1] + sign * 0.0105 * turn
        m.tpgmm.means[6:, :3] = shared[-1] + sign * (0.06 + 0.03 * np.arange(5))[:, None] * turn
    hand = np.tile(shared[-1], (600, 1))
    s4, s6 = (np.clip(np.arange(600) / n, 0.0, 1.0)[:, None] for n in (400.0, 600.0))
    push = hand - 0.03 * (10 * s4**3 - 15 * s4**4 + 6 * s4**5) * turn
    pull = hand + (0.07 * np.array([1.0, 0.0, 0.0]) + 0.02 * turn) * (10 * s6**3 - 15 * s6**4 + 6 * s6**5)
    for path, j in ((push, 1), (pull, 0)):
        post = OptionPosterior([A, B], None, DT, evidence="direction")
        post.set_frames([])
        p, _ = _drive(post, path, np.full(600, 0.41), 0.0, np.random.default_rng(2), hands=hand)
        if path is push:
            decided = np.flatnonzero(p[:, 1] >= 0.9)
            assert decided.size and decided[0] * DT <= 0.3, (decided[:1], p[:, 1].max())
        else:
            assert p[:, 0].max() <= 0.6, p[:, 0].max()


def test_first_motion_towards_reads_the_device_not_the_posterior():
    """``first_motion_towards`` on a 2 s log: the device shakes (2 mm, 9 Hz tremor: up to 11 cm/s,
    but 4 mm each way) the first second towards either option's goal (above and below the hand),
    then a minimum-jerk push of 3 cm towards option 0's starts at 1.2 s: the motion is found
    within 20 ms of its start, and there is none towards option 1; the posterior's own evidence
    is not in the log at all."""
    from teleassist.scenarios.runner import first_motion_towards

    n = 2000
    t = np.arange(n) * DT
    hand = np.array([0.4, -0.2, -0.1])
    goals = np.stack([hand + [0.0, 0.0, 0.05], hand - [0.0, 0.0, 0.05]])
    v = np.zeros((n, 2, 3))
    v[:, 1, 2] = 0.002 * 2 * math.pi * 9.0 * np.cos(2 * math.pi * 9.0 * t) * (t < 1.0)
    s = np.clip((t - 1.2) / 0.3, 0.0, 1.0)
    v[:, 1, 2] += 0.03 * (30 * s**2 - 60 * s**3 + 30 * s**4) / 0.3 * (t >= 1.2)
    log = _Log(t=t, hand_pos=np.tile(hand, (n, 2, 1)), cmd_vel=v, engaged=np.ones(n, bool), link_up=np.ones(n, bool),
               option_goals=np.tile(goals, (n, 1, 1)))
    log.header = {"hands": ["left", "right"], "controlled_hands": ["right"]}
    k = first_motion_towards(log, 0)
    assert k.size == 1 and 1.2 <= t[k[0]] <= 1.22, t[k]
    assert first_motion_towards(log, 1).size == 0


def test_first_motion_towards_is_not_a_pull_back():
    """A 7 cm minimum-jerk pull of the device in 0.6 s back towards where the hands were
    (``option_backs``, 7 cm along +x) carried 2 cm towards option 0's goal (5 cm up) is no motion
    towards option 0 (at its peak 0.22 m/s back, 0.06 m/s up); the same pull without the
    backs in the log (a log from before them) is."""
    from teleassist.scenarios.runner import first_motion_towards

    n = 1000
    t = np.arange(n) * DT
    hand = np.array([0.4, -0.2, -0.1])
    goals = np.stack([hand + [0.0, 0.0, 0.05], hand - [0.0, 0.0, 0.05]])
    s = np.clip((t - 0.1) / 0.6, 0.0, 1.0)[:, None]
    v = np.zeros((n, 2, 3))
    v[:, 1] = (30 * s**2 - 60 * s**3 + 30 * s**4) / 0.6 * np.array([0.07, 0.0, 0.02])
    log = _Log(t=t, hand_pos=np.tile(hand, (n, 2, 1)), cmd_vel=v, engaged=np.ones(n, bool), link_up=np.ones(n, bool),
               option_goals=np.tile(goals, (n, 1, 1)))
    log.header = {"hands": ["left", "right"], "controlled_hands": ["right"]}
    assert first_motion_towards(log, 0).size == 1
    log["option_backs"] = np.tile(hand + [0.07, 0.0, 0.0], (n, 2, 1))
    assert first_motion_towards(log, 0).size == 0


def test_each_option_is_wanted_in_half_the_seeds():
    """A sweep of 20 hashed seeds (root seed 7) of valve_options: in every cell 10 trials want
    open and 10 close (the seed's parity is the replicate's), the seeds all distinct."""
    from teleassist.scenarios.evaluation import Sweep

    task = load_task("valve_options")
    specs = Sweep("valve_options", modes=("teleop", "shared"), conditions=("nominal",), seeds=20, root_seed=7).trials()
    for mode in ("teleop", "shared"):
        wanted = [task.wanted_option(s.condition, s.seed) for s in specs if s.mode == mode]
        assert wanted.count("open") == 10 and wanted.count("close") == 10
    assert len({s.seed for s in specs}) == len(specs)


@pytest.mark.slow
def test_closed_loop_option_switch_mid_turn_is_smooth():
    """valve_options shared, want_close, seed 0, without the wait at the split (option_hold = 0):
    the robot starts opening (the prior's option), the person pushes the other way, and the
    posterior switches to close with the valve at about +50°. The torque steps by ≤ 5 N·m per tick
    over the first 6 s (measured 3.8 N·m; 20.6 before the cross-fades started from the command
    given and lasted 0.2 s after a switch)."""
    from teleassist.scenarios.runner import run_trial

    task = load_task("valve_options").with_overrides({"model.option_hold": 0.0})
    log = run_trial(task, "shared", 0, "want_close", duration=6.0).log
    opt = np.asarray(log["option"]).ravel()
    assert opt[0] == 0 and opt[-1] == 1, "the test needs a switch"
    assert np.degrees(np.asarray(log["valve_angle"]).ravel()[np.argmax(opt > 0.5)]) > 30.0
    assert np.abs(np.diff(np.asarray(log["tau"]), axis=0)).max() <= 5.0
