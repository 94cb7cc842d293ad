"""Closed-loop trials of a task in the headless simulator, and the evaluation table.

``run_trial(task, mode, seed)`` samples a scene, builds the world and (for teleop/shared) a
scripted operator for the evaluation ``condition``, runs the :class:`teleassist.Assistant` in the
loop and returns the log with the task's success metrics. ``evaluate(task, modes, conditions,
seeds)`` repeats that and aggregates the rows of the README's table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..assistant import Assistant, TaskModel
from ..errors import ConfigError, InputError
from .assist_metrics import assist_metrics
from .metrics import wilson_interval
from .task import Scene, Task, load_task

#: the planner's worker when a trial runs live (the choice is argued in the README's benchmarks)
LIVE_PLANNER_WORKER = "process"

__all__ = [
    "AssistantController", "Trial", "evaluate", "fit_model", "format_orientation_table", "format_table", "run_standing_trial", "run_trial",
    "runs_autonomous", "split_rows",
]


class AssistantController:
    """Adapter: the simulator's controller interface around an :class:`Assistant`.

    The scene's frames are taken from the scene (the robot base and the object's resting pose);
    ``move_frames(t, frames)`` lets a test move them during a run (what a perception module would
    report). ``orientations``: the frames' grips (:meth:`Assistant.set_frames`; a valve pose task's,
    :func:`teleassist.scenarios.oriented.grip_orientations`); a moved frame's grip is dropped (it was the
    scene's at the old pose).
    """

    def __init__(self, assistant: Assistant, scene: Scene, observer: Any = None, orientations: dict | None = None) -> None:
        self.assistant = assistant
        self.observer = observer
        self.frames = dict(scene.frames)
        self.orientations = dict(orientations) if orientations else None
        self.assistant.set_frames(self.frames, self.orientations)

    def move_frames(self, frames: dict) -> None:
        self.frames.update(frames)
        if self.orientations:
            self.orientations = {n: R for n, R in self.orientations.items() if n not in frames} or None
        self.assistant.set_frames(self.frames, self.orientations)

    def step(self, t: float, observation: Any, command: Any):
        from ..sim import ControlOutput

        if self.observer is not None:
            self.observer(observation)
        forces = {h: observation.constraint_force[i] for i, h in enumerate(observation.hand_names)}
        holding = {h: observation.grasped.get(h) is not None for h in observation.hand_names}  # the gripper's report
        out = self.assistant.step(t, observation.q, observation.v, command, wrist_forces=forces, holding=holding)
        return ControlOutput(out.tau, out.grasp, out.internals)


_MODELS: dict[tuple, TaskModel] = {}
# top-level tables of a task file that neither the demonstrations nor the model read
_NOT_IN_MODEL = ("description", "duration", "operator", "conditions", "success")


def fit_model(task: Task, n_demos: int | None = None, seed: int = 0) -> TaskModel:
    """The task's model learned from its scripted demonstrations (cached per process).

    The cache is keyed by the task's table (file and overrides, :meth:`Task.fingerprint`) without
    the tables that do not reach the model (operator, conditions, success, duration), so a sweep
    over an operator setting fits the model once per process.
    """
    n = task.demo_count if n_demos is None else int(n_demos)
    key = (task.fingerprint(exclude=_NOT_IN_MODEL), n, int(seed))
    if key not in _MODELS:
        if len(_MODELS) >= 8:
            _MODELS.pop(next(iter(_MODELS)))
        if task.options:  # one model per option, each from its own demonstrations (same scenes: same seed)
            demos = {o: task.option_task(o).demonstrations(n, np.random.default_rng(seed)) for o in task.options}
            _MODELS[key] = TaskModel.fit_options(task, demos)
        elif getattr(task, "orientation", False):  # hands as poses: demonstrations with the hands' orientation
            rng = np.random.default_rng(seed)
            if hasattr(task, "oriented_demonstrations"):
                demos = task.oriented_demonstrations(n, rng)
            else:
                from .oriented import oriented_valve_demonstrations

                demos = oriented_valve_demonstrations(task, n, rng)
            _MODELS[key] = TaskModel.fit(task, demos)
        else:
            _MODELS[key] = TaskModel.fit(task, task.demonstrations(n, np.random.default_rng(seed)))
    return _MODELS[key]


@dataclass
class Trial:
    """One closed-loop trial: the log, the scene and the metrics (``metrics["success"]``)."""

    log: Any
    scene: Scene
    metrics: dict


def run_trial(
    task: Task | str,
    mode: str = "shared",
    seed: int = 0,
    condition: str = "nominal",
    *,
    robot: Any = None,
    model: TaskModel | None = None,
    duration: float | None = None,
    progress: bool = False,
    operator: Any = None,
    early_stop: bool = True,
    realtime: bool = False,
    observer: Any = None,
    planner_worker: str | None = None,
    planner_latency: float = 0.0,
    on_tick: Any = None,
    rt_priority: int | None = None,
    check_reach: bool = True,
    grip_frames: bool = True,
) -> Trial:
    """Run one trial of ``task`` in ``mode`` ("teleop" | "autonomous" | "shared").

    ``seed`` seeds the scene and the operator (one ``numpy.random.Generator``); ``condition`` names
    a table of the task file's ``[conditions]`` ("nominal", "noisy_delayed", "dropout",
    "out_of_range", ...). ``operator`` replaces the scripted one (e.g. a UDP or recorded operator).
    ``planner_worker`` / ``planner_latency`` [s]: the assistant's plan hand-over
    (:mod:`teleassist.assistant.worker`); default ``"sync"`` at 0 s (reproducible; today's logs),
    ``"process"`` when ``realtime`` (the asynchronous worker is what runs live). ``realtime`` paces
    the loop to the wall clock (:class:`teleassist.sim.realtime.Pacer`); ``on_tick`` and
    ``rt_priority`` are passed to :func:`teleassist.sim.run`.
    A scene the robot cannot reach (:meth:`Task.unreachable`) is a ConfigError before the run
    (``check_reach=False`` runs it anyway, e.g. to test the safety layers).
    ``grip_frames``: give the assistant the scene's grip as the valve frame's orientation
    (:func:`teleassist.scenarios.oriented.grip_orientations`, :meth:`Assistant.set_frames`); on by
    default since session 22: session 21's evaluation lost 3 of 20 out-of-range grasps with it, the
    close waiting for ever with the hands at the hold (:meth:`Assistant._close_wait_at_hold`); a scene
    whose grip is not rolled (every in-range scene) runs the same numbers either way.
    """
    from ..robot import load_robot
    from ..sim import World, run

    task = load_task(task) if isinstance(task, (str, Path)) else task
    if condition not in task.conditions:
        raise InputError(f"condition: unknown {condition!r}; {task.name} has {sorted(task.conditions)}")
    cond = task.conditions[condition]
    robot = load_robot(task.robot) if robot is None else robot
    model = fit_model(task) if model is None else model
    rng = np.random.default_rng(seed)
    scene = task.sample_scene(rng, cond.get("scene", "in"))
    if check_reach and not getattr(robot, "floating_base", False):
        why = task.unreachable(scene, robot)
        if why:  # refused before the run: the QP could only fall back and the joints hit their stops
            raise ConfigError(task.source, f"scene.{scene.range}", f"the scene of seed {seed} is out of the robot's reach: {why}")
    if getattr(robot, "floating_base", False):
        from ..sim.feet import StandingWorld, standing_robot

        robot = standing_robot(robot)  # pelvis at the scenes' origin, feet on the ground
        world = StandingWorld(robot, task.objects(scene), control_dt=1e-3)
    else:
        world = World(robot, task.objects(scene), control_dt=1e-3)
    if planner_worker is None:
        planner_worker = LIVE_PLANNER_WORKER if realtime else "sync"
    assistant = Assistant(model, robot, mode=mode, control_dt=world.control_dt, planner_worker=planner_worker, planner_latency=planner_latency)
    from .oriented import grip_orientations

    controller = AssistantController(assistant, scene, observer, grip_orientations(task, scene) if grip_frames else None)
    operator_label = "none"
    # a task with options: the operator wants one (the condition's, or by the seed's parity); its
    # intent, target and success are that option's task's (autonomous mode: the option it chose)
    # (a passive, absent or outside operator, e.g. udp:, wants what nobody knows unless the condition
    # names it: judged on the option the assistant chose)
    wants = "option" in cond or (operator is None and mode != "autonomous" and task.operator_kind(condition) not in ("passive", "absent"))
    wanted = task.wanted_option(condition, seed) if task.options and wants else None
    intent_task = task.option_task(wanted) if wanted is not None else task
    if wanted is not None:
        scene = Scene(scene.frames, {**scene.params, **intent_task.impl.scene_params(intent_task, rng)}, scene.range)
    if operator is None and mode != "autonomous":
        operator = intent_task.operator(scene, rng, condition)
        operator_label = task.operator_kind(condition)
    elif operator is not None:
        operator_label = type(operator).__name__
    if hasattr(operator, "expect_assistance"):
        operator.expect_assistance(mode != "teleop")  # a person knows whether the robot assists
    target = intent_task.impl.target_turn(intent_task, scene, cond) if hasattr(task.impl, "target_turn") else None
    duration = task.duration if duration is None else float(duration)
    op_end = _operator_end(operator)

    finished: list[float] = []

    def stop(obs) -> str | None:
        """Stop 1 s after both the model's phase and the operator's script are over."""
        done_model = assistant.phase >= 1.0 or mode == "teleop"
        if hasattr(operator, "finished"):  # a reacting person: done when it has seen its intent reached
            done_op = mode == "autonomous" or operator.finished(obs.t)
        else:
            done_op = operator is None or mode == "autonomous" or (op_end is not None and obs.t >= op_end)
        if not (early_stop and done_model and done_op):
            return None
        if not finished:
            finished.append(obs.t)
        return "task finished" if obs.t >= finished[0] + 1.0 else None

    header = {
        "task": task.name,
        "task_source": str(task.source),
        "mode": mode,
        "condition": condition,
        "scene": scene.to_dict(),
        "tau_max": robot.tau_max.tolist(),
        "stiffness_unit_mass": assistant.m_eff,
        "controlled_hands": list(task.hands),
    }
    if target is not None:
        header["target_turn"] = float(target)
    if task.options:
        header["options"] = list(task.options)
        header["option_wanted"] = wanted or ""
    header["planner_worker"] = planner_worker
    header["planner_latency"] = float(planner_latency)
    try:
        log = run(world, controller, operator, duration, seed=seed, stop=stop, progress=progress, header=header,
                  realtime=realtime, on_tick=on_tick, rt_priority=rt_priority)
    finally:
        assistant.close()
    if task.options:
        metrics = option_metrics(task, log, scene, cond, wanted)
    else:
        metrics = task.success(log, scene)
    metrics.update(assist_metrics(log))
    if log.header.get("diverged"):  # the robot fell or the simulation fell apart: a failed trial, whatever the state then
        metrics.update(success=False, reason="fell" if log.header.get("fell") else "diverged")
        if "option_done" in metrics:
            metrics["option_done"] = False
    metrics.update(task=task.name, mode=mode, condition=condition, seed=seed, operator=operator_label)
    return Trial(log, scene, metrics)


def option_metrics(task: Task, log: Any, scene: Scene, cond: dict, wanted: str | None) -> dict:
    """Success of a task with options, judged on the option the operator wanted (autonomous: the
    option the assistant ended with), and the options' metrics:

    * ``option_wanted``, ``option_chosen`` (the assistant's active option at the end),
      ``option_done``: the world did the judged option (its task's success, judged on the world's
      state alone: the valve's angle, the box's place), whatever the assistant's posterior ended on;
      ``option_agreed``: the assistant's posterior ended on the judged option (its active option;
      always true in autonomous mode, where the judged option is the chosen one);
    * ``time_to_decision`` [s]: from the operator's first motion towards the wanted option
      (:func:`first_motion_towards`: read from the device and the hands, not from the posterior)
      to the first tick at or after it with its probability ≥ 0.9; 0 when it was already decided,
      NaN when the operator never moved towards it (the robot did it unasked) or it was never
      decided; ``decision_time`` [s]: when it was first ≥ 0.9 (NaN: never); ``option_moved``: the
      operator moved towards the wanted option; ``motion_start`` [s]: when (NaN: never).
    """
    names = list(task.options)
    t = np.asarray(log["t"])
    chosen_i = int(np.asarray(log["option"])[-1]) if "option" in log else 0
    chosen = names[chosen_i]
    judge = wanted if wanted is not None else chosen
    jt = task.option_task(judge)
    jscene = Scene(scene.frames, {**scene.params, **jt.impl.scene_params(jt, np.random.default_rng(0))}, scene.range)
    if hasattr(jt.impl, "target_turn"):
        log.header["target_turn"] = float(jt.impl.target_turn(jt, jscene, cond))
    m = jt.success(log, jscene)
    m.update(option_wanted=wanted or "", option_chosen=chosen, option_done=bool(m["success"]), option_agreed=chosen == judge)
    ttd = dec = math.nan
    moved = False
    if "option_p" in log:
        j = names.index(judge)
        p = np.asarray(log["option_p"]).reshape(t.size, -1)[:, j]
        if "option_goals" in log:
            towards = first_motion_towards(log, j)
        else:  # logs from before session 6: the posterior's own evidence (0 for the best, < 0 for one worse by > δ)
            ev = np.asarray(log["option_evidence"]).reshape(t.size, -1)
            towards = np.flatnonzero(ev[:, j] - np.delete(ev, j, axis=1).max(axis=1) > 0.0)[:1]
        decided = np.flatnonzero(p >= 0.9)
        dec = float(t[decided[0]]) if decided.size else math.nan
        moved = bool(towards.size)
        if towards.size:
            after = decided[decided >= towards[0]]
            if decided.size and decided[0] <= towards[0]:
                ttd = 0.0
            elif after.size:
                ttd = float(t[after[0]] - t[towards[0]])
    m.update(time_to_decision=ttd, decision_time=dec, option_moved=moved, motion_start=float(t[towards[0]]) if moved else math.nan)
    return m


#: [m/s] the device moves this much faster towards the wanted option's next goal than towards any
#: other's at every tick of a motion towards it, and [m] goes at least this far towards that goal
MOTION_SPEED = 0.01
MOTION_DISTANCE = 0.01


def first_motion_towards(log: Any, j: int) -> np.ndarray:
    """The operator's first motion towards option ``j``: (0,) or (1,) the tick index where it starts.

    At each tick with the link up and the clutch held, the device's velocity v_h (``cmd_vel``, the
    controlled hands) gives the speed towards each option's next goal g_oh (``option_goals``, from
    the measured hands x_h): s_o = Σ_h v_h · (g_oh − x_h) / max(‖g_oh − x_h‖, 2 cm) [m/s]. A motion
    towards j is a run of ticks with s_j − max_{o≠j} s_o ≥ ``MOTION_SPEED`` (1 cm/s) over which
    the device goes ``MOTION_DISTANCE`` (1 cm) or more towards j's goal (∫ s_j dt); its first tick
    (the onset, 17 ms into a 3 cm minimum-jerk push of 0.3 s) is returned. A 2 mm tremor goes 4 mm
    each way; the reacting person's submovements go several cm. Before the options part their
    next goals are the same (:meth:`OptionPosterior.goals`), so no motion there is towards one.
    Nor is a motion faster back towards where the hands were (``option_backs``, the options'
    :meth:`OptionPosterior.backs`: at the grasp, the pre-grasp standoff) than towards j's goal:
    s_j − max_o s_back,o ≥ ``MOTION_SPEED`` too (valve seed 5484389480993454498: the person took
    over to go back 7 cm to the standoff, 0.16 m/s back and 0.04 m/s of it towards open; its real
    push towards open came 1 s later). The posterior's own state (its low-pass, dead zone) plays
    no part."""
    t = np.asarray(log["t"], float)
    n = t.size
    G = np.asarray(log["option_goals"], float).reshape(n, -1, np.asarray(log["option_goals"]).shape[-1])
    D = G.shape[2]
    names = list(log.header.get("hands", [])) if hasattr(log, "header") else []
    ctrl = list(log.header.get("controlled_hands", [])) if hasattr(log, "header") else []
    idx = [names.index(h) for h in ctrl] if ctrl and all(h in names for h in ctrl) else list(range(D // 3))
    x = np.asarray(log["hand_pos"], float).reshape(n, -1, 3)[:, idx].reshape(n, D)
    v = np.asarray(log["cmd_vel"], float).reshape(n, -1, 3)[:, idx].reshape(n, D)
    on = np.ones(n, bool)
    for key in ("link_up", "engaged"):
        if key in log:
            on &= np.asarray(log[key], bool).reshape(n)
    on &= np.all(np.isfinite(v), axis=1)
    d = (G - x[:, None, :]).reshape(n, G.shape[1], -1, 3)
    u = d / np.maximum(np.linalg.norm(d, axis=3, keepdims=True), 0.02)
    s = np.einsum("nohj,nhj->no", u, np.nan_to_num(v).reshape(n, -1, 3))
    lead = s[:, j] - np.delete(s, j, axis=1).max(axis=1) if G.shape[1] > 1 else s[:, j]
    if "option_backs" in log:  # (logs from before session 7 have none)
        B = np.asarray(log["option_backs"], float).reshape(n, G.shape[1], -1, 3)
        b = B - x.reshape(n, 1, -1, 3)
        ub = b / np.maximum(np.linalg.norm(b, axis=3, keepdims=True), 0.02)
        back = np.einsum("nohj,nhj->no", ub, np.nan_to_num(v).reshape(n, -1, 3)).max(axis=1)
        lead = np.minimum(lead, s[:, j] - back)
    ok = on & (lead >= MOTION_SPEED)
    dt = float(np.median(np.diff(t))) if n > 1 else 1e-3
    start, went = -1, 0.0
    for i in np.flatnonzero(ok | np.r_[False, ok[:-1]]):  # the run's ticks and the tick after each
        if not ok[i]:
            start, went = -1, 0.0
            continue
        if start < 0 or not ok[i - 1]:
            start, went = int(i), 0.0
        went += float(s[i, j]) * dt
        if went >= MOTION_DISTANCE:
            return np.array([start])
    return np.zeros(0, int)


def _operator_end(operator: Any) -> float | None:
    """When a scripted operator's intent is over (+ latency + 0.5 s to settle) [s]."""
    intent = getattr(operator, "intent", None)
    if not intent or not isinstance(intent, dict):
        return None
    ends = [sum(w.duration + w.hold for w in wps) for wps in intent.values()]
    return max(ends) + float(getattr(operator, "latency", 0.0)) + 0.5


def evaluate(
    task: Task | str,
    modes: Sequence[str] = ("teleop", "autonomous", "shared"),
    conditions: Sequence[str] | None = None,
    seeds: Iterable[int] = range(5),
    progress: bool = False,
) -> list[dict]:
    """Run every (mode × condition × seed) trial in this process; one aggregated row per (mode, condition).

    The seeds are used as given (``run_trial(..., seed=s)``); the evaluation engine
    (:mod:`teleassist.scenarios.evaluation`) runs the trials. Autonomous mode is not crossed with
    the operator-only conditions.
    """
    from .evaluation import Sweep, evaluation_rows, run_trials

    task = load_task(task) if isinstance(task, (str, Path)) else task
    sweep = Sweep(
        str(task.source), modes, conditions, seeds=list(seeds), plain_seeds=True, log_every=0,
        sets={k: [v] for k, v in task.overrides.items()},
    )  # fmt: skip
    result = run_trials(sweep.trials(), progress=progress)
    return evaluation_rows(result.records)


def runs_autonomous(task: Task, condition: str) -> bool:
    """Whether autonomous mode is worth running in ``condition``: only when the condition changes
    something beside the operator (the scene), and once (in the reacting operator's table)."""
    if condition == "nominal":
        return True
    cond = task.conditions[condition]
    return task.operator_kind(condition) == "reacting" and "scene" in cond


def split_rows(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """The rows of the reacting / passive / absent operator (first table) and of the scripted one
    (second table); autonomous rows go with the first."""
    scripted = [r for r in rows if r.get("operator") == "scripted"]
    return [r for r in rows if r.get("operator") != "scripted"], scripted


def _aggregate(task: str, mode: str, cond: str, trials: list[dict]) -> dict:
    def med(key: str) -> float:
        vals = np.array([t.get(key, math.nan) for t in trials], dtype=float)
        vals = vals[np.isfinite(vals)]
        return float(np.median(vals)) if vals.size else math.nan

    k = int(np.sum([bool(t["success"]) for t in trials]))
    lo, hi = wilson_interval(k, len(trials))
    ops = sorted({str(t.get("operator", "?")) for t in trials})
    extra = {}
    if any("option_done" in t for t in trials):  # a task with options (teleassist.assistant.options)
        done = int(np.sum([bool(t.get("option_done", False)) for t in trials]))
        dlo, dhi = wilson_interval(done, len(trials))
        ttd = np.array([t.get("time_to_decision", math.nan) for t in trials], dtype=float)
        moved = np.array([bool(t.get("option_moved", False)) for t in trials])
        fast = int(np.sum(np.isfinite(ttd) & (ttd <= 1.0)))
        agreed = int(np.sum([bool(t.get("option_agreed", False)) for t in trials]))
        extra = dict(
            option_agreed_rate=agreed / len(trials),
            option_done_rate=done / len(trials), option_done_low=dlo, option_done_high=dhi,
            time_to_decision=med("time_to_decision"),
            time_to_decision_max=float(np.nanmax(ttd)) if np.isfinite(ttd).any() else math.nan,
            decided_within_1s=fast, decisions=int(np.sum(moved)),
            wanted=", ".join(f"{o} {sum(t.get('option_wanted') == o for t in trials)}" for o in sorted({t.get("option_wanted") for t in trials} - {"", None})),
        )
    if any("grasp_orientation_error" in t for t in trials):  # a task with orientation (valve.orientation_metrics)
        goe = np.array([t.get("grasp_orientation_error", math.nan) for t in trials], dtype=float)
        wm = np.array([t.get("wrist_margin", math.nan) for t in trials], dtype=float)
        closed = goe[np.isfinite(goe)]
        sw = np.array([t.get("grasp_swing_error", math.nan) for t in trials], dtype=float)
        sw = sw[np.isfinite(sw)]
        extra.update(
            grasp_swing_error=float(np.median(sw)) if sw.size else math.nan,
            grasp_swing_error_max=float(sw.max()) if sw.size else math.nan,
            grasp_swing_within_5=int(np.sum(sw <= 5.0)),
            grasp_orientation_error=med("grasp_orientation_error"),
            grasp_orientation_error_max=float(closed.max()) if closed.size else math.nan,
            grasp_orientation_within_5=int(np.sum(closed <= 5.0)), grasp_closes=int(closed.size),
            wrist_margin=float(np.nanmin(wm)) if np.isfinite(wm).any() else math.nan,
            wrist_margin_median=med("wrist_margin"),
            wrist_stop_trials=int(np.sum([int(t.get("wrist_stop_ticks", 0)) > 0 for t in trials])),
            peak_torque=med("peak_torque"),
            grasp_force=med("grasp_force"),
        )
    return dict(**extra,
        task=task,
        condition=cond,
        mode=mode,
        operator=ops[0] if len(ops) == 1 else "/".join(ops),
        n=len(trials),
        success_rate=k / len(trials) if trials else math.nan,
        success_low=lo,
        success_high=hi,
        completion_time=med("completion_time"),
        final_error=med("final_error"),
        device_path=med("device_path"),
        engaged_time=med("engaged_time"),
        submovements=med("submovements"),
        authority_share=med("authority_share"),
        peak_force=med("peak_force"),
        max_torque_ratio=float(np.nanmax([t["max_torque_ratio"] for t in trials])),
        qp_fallbacks=int(np.sum([t["qp_fallbacks"] for t in trials])),
        disagreement_time=med("disagreement_time"),
        yield_fired=_fraction(trials, "yield_fired"),
        override_latency=_median_with_inf(trials, "override_latency"),
    )


def _fraction(trials: list[dict], key: str) -> float:
    """Fraction of the trials where the flag ``key`` is true (NaN when no trial logged it)."""
    vals = [t[key] for t in trials if key in t and not (isinstance(t[key], float) and math.isnan(t[key]))]
    return float(np.mean([bool(v) for v in vals])) if vals else math.nan


def _median_with_inf(trials: list[dict], key: str) -> float:
    """Median of ``key`` over the trials that have it, an infinite value (never happened) counted
    as the largest; NaN when none has it."""
    vals = np.array([t.get(key, math.nan) for t in trials], dtype=float)
    vals = vals[~np.isnan(vals)]
    return float(np.median(vals)) if vals.size else math.nan


def format_option_table(rows: list[dict]) -> str:
    """The option tasks' rows of :func:`evaluate` (those with ``option_done_rate``): the wanted
    option done (Wilson 95 %), the time to decision (median, max) [s] and how many of the trials in
    which the operator moved towards its option were decided within 1 s. "" when there are none."""
    rows = [r for r in rows if "option_done_rate" in r]
    if not rows:
        return ""
    lines = [
        "| task | condition | mode | n | wanted | option done [95 % CI] | posterior agreed | time to decision median / max [s] | decided ≤ 1 s |",
        "|" + "---|" * 9,
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['condition']} | {r['mode']} | {r['n']} | {r.get('wanted') or 'none (autonomous)'} | "
            f"{100 * r['option_done_rate']:.0f} % [{100 * r['option_done_low']:.0f}, {100 * r['option_done_high']:.0f}] | "
            f"{100 * r.get('option_agreed_rate', math.nan):.0f} % | "
            f"{r['time_to_decision']:.2f} / {r['time_to_decision_max']:.2f} | {r['decided_within_1s']} of {r['decisions']} |"
        )
    return "\n".join(lines)


def format_orientation_table(rows: list[dict]) -> str:
    """The rows of tasks with the hands as poses (those with ``grasp_orientation_error``): the grasp's
    orientation error (median and largest over the trials that closed on the handle, how many within
    5°), the wrist's closest approach to its joint limits (smallest over the cell's trials and median),
    the trials in which a wrist end stop acted, the median peak wrist torque and grasp force, and the
    grasp's swing error (the orientation error with its roll about the valve's axis left out: median,
    largest, how many closes within 5°). "" when no row has them."""
    rows = [r for r in rows if "grasp_orientation_error" in r]
    if not rows:
        return ""
    lines = [
        "| task | condition | mode | n | success | grasp orient. error median / max [°] | ≤ 5° | wrist margin min / median [rad] | "
        "wrist at a stop | peak torque [N·m] | grasp force [N] | swing error (roll about the axis left out) median / max [°], ≤ 5° |",
        "|" + "---|" * 12,
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['condition']} | {r['mode']} | {r['n']} | {100 * r['success_rate']:.0f} % | "
            f"{_cell(r['grasp_orientation_error'], '.1f')} / {_cell(r['grasp_orientation_error_max'], '.1f')} | "
            f"{r['grasp_orientation_within_5']} of {r['grasp_closes']} | "
            f"{_cell(r['wrist_margin'], '.3f')} / {_cell(r['wrist_margin_median'], '.3f')} | {r['wrist_stop_trials']} of {r['n']} | "
            f"{_cell(r['peak_torque'], '.1f')} | {_cell(r['grasp_force'], '.1f')} | "
            f"{_cell(r.get('grasp_swing_error', math.nan), '.1f')} / {_cell(r.get('grasp_swing_error_max', math.nan), '.1f')}, "
            f"{r.get('grasp_swing_within_5', 0)} |"
        )
    return "\n".join(lines)


def format_table(rows: list[dict]) -> str:
    """A markdown table of :func:`evaluate`'s rows. Success with its Wilson 95 % interval; time,
    error and workload columns are medians over the trials (time over the successful ones)."""
    head = (
        "| task | condition | operator | mode | n | success [95 % CI] | time [s] | final error | device path [m] | "
        "engaged [s] | submovements | authority share [m/s] | peak force [N] | max τ/τmax | QP fallbacks | "
        "disagreement [s] | yield fired | override latency [s] |"
    )
    sep = "|" + "---|" * 18
    lines = [head, sep]
    for r in rows:
        lo, hi = r.get("success_low", math.nan), r.get("success_high", math.nan)
        lines.append(
            f"| {r['task']} | {r['condition']} | {r.get('operator', '?')} | {r['mode']} | {r['n']} | "
            f"{100 * r['success_rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] | "
            f"{r['completion_time']:.1f} | {r['final_error']:.3g} | {r['device_path']:.2f} | {r['engaged_time']:.1f} | "
            f"{r['submovements']:.0f} | {r['authority_share']:.2f} | {r['peak_force']:.1f} | "
            f"{r['max_torque_ratio']:.2f} | {r['qp_fallbacks']} | "
            f"{_cell(r.get('disagreement_time'), '.2f')} | {_cell(r.get('yield_fired'), '.0%')} | {_cell(r.get('override_latency'), '.2f')} |"
        )
    return "\n".join(lines)


def _cell(v, fmt: str) -> str:
    """A table cell: ``–`` for a metric the cell's trials did not log (NaN)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if fmt.endswith("%"):
        return f"{100 * v:.0f} %"
    return f"{v:{fmt}}"


def run_standing_trial(task, mode: str = "autonomous", seed: int = 0, *, robot=None, **kwargs):
    """:func:`run_trial` with a standing floating-base robot (default ``talos``); ``run_trial`` builds
    the :class:`~teleassist.sim.feet.StandingWorld` and the assistant the
    :class:`~teleassist.robot.wholebody.WholeBodyQP` from ``robot.floating_base``."""
    from ..robot import load_robot

    return run_trial(task, mode, seed, robot=load_robot("talos") if robot is None else robot, **kwargs)
