"""A console session: trials of a task, one after another, in real time, each recorded as a ``Log``.

The simulation runs in its own thread (:meth:`ConsoleSession.run`): a trial is exactly
``teleassist.sim.run`` (the loop of ``teleassist run``, paced to the wall clock) with the
:class:`~teleassist.console.operator.ConsoleOperator` as the operator and the task's
:class:`~teleassist.Assistant` as the controller, so its log has the same arrays and header as a
``teleassist run`` log (plus the ``console_mode`` internal and a ``console`` header entry): it
replays with ``teleassist replay`` and is learnt from with ``teleassist fit --demos``. A trial ends
on a reset (a new seeded scene follows), on quit, or at the time limit (then a new scene follows).

What the page shows is published by the simulation thread as an immutable snapshot at most
``view_rate`` times a second of wall time (:attr:`ConsoleSession.snapshot`); the server thread only
reads it, woken by :attr:`ConsoleSession.on_publish` (so a frame goes out when it is new, not at
the next of the server's own deadlines).
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..control.sharing import MODES
from ..errors import InputError
from .operator import ConsoleOperator

__all__ = ["ConsoleSession", "Snapshot", "TrialScene"]


@dataclass(frozen=True)
class TrialScene:
    """The scene of one trial, for the view: ``scene_id`` increases with every trial."""

    scene_id: int
    seed: int
    objects: tuple
    frames: dict  # name -> (4, 4) pose [m], world
    hands: tuple[str, ...]  # the hands the operator drives


@dataclass(frozen=True)
class Snapshot:
    """What the page shows at one instant (copies; never mutated)."""

    scene_id: int
    t: float  # [s] simulation time
    q: np.ndarray  # robot configuration
    objects_q: tuple  # one configuration per object
    hand_pos: np.ndarray  # (H, 3) [m] the driven hands
    stiffness: np.ndarray  # (H, 3, 3) [N/m] the driven hands
    target: np.ndarray | None  # (H, 3) [m] the commanded target while the clutch is held
    readout: dict


def _objects_q(observation, objects) -> tuple:
    out = []
    for obj in objects:
        st = observation.objects[obj.name]
        if st.kind == "valve":
            out.append(np.array([st.angle]))
        else:
            out.append(np.concatenate([st.position, st.quaternion]))
    return tuple(out)


class _Controller:
    """The task's controller (``AssistantController``) plus what the console needs at each tick:
    the mode as an internal, the latency stamps of the events this tick used, the snapshot."""

    def __init__(self, session: "ConsoleSession", inner, trial: TrialScene) -> None:
        self.session, self.inner, self.trial = session, inner, trial
        self._last_publish = -math.inf
        self._wall0 = time.monotonic()
        self._t0: float | None = None

    def step(self, t, observation, command):
        out = self.inner.step(t, observation, command)
        session, op = self.session, self.session.operator
        now = time.monotonic()
        if op.applied:
            epoch_ms = time.time() * 1e3
            for seq, stamp, arrival in op.applied:
                session._record_latency(seq, None if stamp is None else epoch_ms - stamp, 1e3 * (now - arrival))
        out.internals["console_mode"] = np.array(float(MODES.index(session.assistant.mode)))
        if self._t0 is None:
            self._t0, self._wall0 = t, now
        period = 1.0 / session.view_rate
        if now - self._last_publish >= period:
            # on a grid of deadlines, not "a period after the last one": with ticks of ~10-17 ms wall
            # (the loop below real time) the latter published every 2nd tick, ~30/s instead of 50;
            # at most half a period late, so that a late tick is not followed by a burst (the page
            # draws only the newest state of an animation frame)
            self._last_publish = max(self._last_publish + period, now - 0.5 * period)
            session._publish(t, observation, out, self.trial, (t - self._t0) / max(now - self._wall0, 1e-9))
        return out


class ConsoleSession:
    """Trials of ``task`` driven from the console.

    Args:
        task: a task name / path or a loaded :class:`~teleassist.scenarios.task.Task`.
        robot: robot name / path (default: the task's).
        mode: the starting mode (``teleop`` | ``shared`` | ``autonomous``).
        seed: the first scene's seed; each new scene takes the next one unless a reset names one.
        out: directory the logs are written to (``<task>_console_<mode>_seed<S>_<n>.npz``).
        duration: time limit of one trial [s] (simulation time).
        model: a fitted :class:`~teleassist.TaskModel` (default: learnt from the task's demos).
        speed: the target's speed at full deflection [m/s].
        realtime: pace the loop to the wall clock (False: as fast as it goes, for tests/replays).
        view_rate: snapshots per second of wall time for the page [Hz].
        bridge: an operator passed on while the page's clutch is released (UDP JSON bridge).
        save: write each trial's log (and metrics JSON) to ``out``.
    """

    def __init__(
        self,
        task: Any,
        robot: Any = None,
        mode: str = "shared",
        seed: int = 0,
        out: str | Path = "runs/console",
        duration: float = 90.0,
        model: Any = None,
        speed: float = 0.2,
        realtime: bool = True,
        view_rate: float = 50.0,
        bridge: Any = None,
        save: bool = True,
        script: dict | None = None,
    ) -> None:
        from ..robot import load_robot
        from ..scenarios import load_task
        from ..scenarios.runner import fit_model

        if mode not in MODES:
            raise InputError(f"mode: expected one of {MODES}, got {mode!r}")
        self.task = load_task(task) if isinstance(task, (str, Path)) else task
        robot = load_robot(robot or self.task.robot) if not hasattr(robot, "model") else robot
        if getattr(robot, "floating_base", False):
            from ..sim.feet import standing_robot

            robot = standing_robot(robot)  # pelvis at the scenes' origin, feet on the ground
        self.robot = robot
        self.model = fit_model(self.task) if model is None else model
        self.start_mode = mode
        self.seed = int(seed)
        self.out = Path(out)
        self.duration = float(duration)
        self.realtime = bool(realtime)
        self.view_rate = float(view_rate)
        self.save = bool(save)
        self.operator = ConsoleOperator(self.task.hands, speed=speed, on_mode=self._set_mode, script=script, bridge=bridge)
        self.assistant = None
        self.trial: TrialScene | None = None
        self.snapshot: Snapshot | None = None
        self.on_publish: list[Any] = []  # called (no arguments) in the simulation thread after each new snapshot
        self.trials: list[dict] = []  # one summary per finished trial
        self.logs: list[Any] = []  # the finished trials' logs (kept when save=False)
        self.latencies: collections.deque = collections.deque(maxlen=2000)  # (seq, key->torque ms, arrival->torque ms)
        self.acks: collections.deque = collections.deque(maxlen=200)  # latencies not yet sent to the page
        self.rejected: collections.Counter = collections.Counter()  # filled by the server
        self.error: BaseException | None = None
        self._scene_counter = 0
        self._done = threading.Event()
        self._ready = threading.Event()

    # -- called in the simulation thread -------------------------------------------------------

    def _set_mode(self, mode: str) -> None:
        self.assistant.set_mode(mode)
        self._mode_changes.append([round(self.operator.tick * 1e-3, 6), mode])

    def _record_latency(self, seq, key_ms, arrival_ms) -> None:
        self.latencies.append((seq, key_ms, arrival_ms))
        self.acks.append((seq, key_ms, arrival_ms))

    def _publish(self, t, observation, out, trial: TrialScene, rt_factor: float) -> None:
        idx = [observation.hand_index(h) for h in trial.hands]
        internals = out.internals
        stiffness = np.asarray(internals.get("stiffness", np.full((len(idx), 3, 3), np.nan)), float)
        option = None
        for key in ("option", "option_index"):
            if key in internals:
                option = float(np.asarray(internals[key]).reshape(-1)[0])
        probs = internals.get("option_posterior", internals.get("option_p"))  # option_p: teleassist.assistant.options
        op = self.operator
        readout = {
            "t": round(float(t), 3),
            "mode": self.assistant.mode,
            "phase": float(internals.get("phase", np.nan)),
            "authority": float(internals.get("authority", np.nan)),
            "stiffness": [np.linalg.eigvalsh(0.5 * (K + K.T)).round(1).tolist() if np.all(np.isfinite(K)) else None for K in stiffness],
            "option": option,
            "option_posterior": None if probs is None else np.asarray(probs, float).round(3).tolist(),
            "link": op.link,
            "clutch": op.clutch,
            "engaged": op.engaged,
            "grasp_request": op.grasp,
            "grasped": [bool(observation.grasped[h] is not None) for h in trial.hands],
            "hand": observation.hand_pos[idx].round(4).tolist(),
            "target": None if op.target is None or not op.engaged else op.target.round(4).tolist(),
            "rt_factor": round(float(rt_factor), 3),
            "qp_ok": bool(float(internals.get("qp_ok", 1.0)) > 0.5),
            "seed": trial.seed,
            "trial": len(self.trials) + 1,
        }
        for name, st in observation.objects.items():
            if st.kind == "valve":
                readout["valve_deg"] = round(math.degrees(st.angle), 1)
                readout["target_deg"] = self._target_deg
            else:
                readout["lift_cm"] = round(100 * (st.position[2] - self._box_z0.get(name, st.position[2])), 1)
                self._box_z0.setdefault(name, st.position[2])
        self.snapshot = Snapshot(
            trial.scene_id,
            float(t),
            observation.q.copy(),
            _objects_q(observation, trial.objects),
            observation.hand_pos[idx].copy(),
            stiffness.copy(),
            None if op.target is None or not op.engaged else op.target.copy(),
            readout,
        )
        for notify in list(self.on_publish):
            notify()

    def _build(self, seed: int):
        """World, assistant and controller of a new trial (as ``scenarios.runner.run_trial``)."""
        from ..assistant import Assistant
        from ..scenarios.runner import AssistantController
        from ..sim import World

        rng = np.random.default_rng(seed)
        scene = self.task.sample_scene(rng, "in")
        objects = self.task.objects(scene)
        if getattr(self.robot, "floating_base", False):
            from ..sim.feet import StandingWorld

            world = StandingWorld(self.robot, objects, control_dt=1e-3)
        else:
            world = World(self.robot, objects, control_dt=1e-3)
        mode = self.assistant.mode if self.assistant is not None else self.start_mode
        self.assistant = Assistant(self.model, self.robot, mode=mode, control_dt=world.control_dt, **self._planner_kwargs())
        from ..scenarios.oriented import grip_orientations

        inner = AssistantController(self.assistant, scene, None, grip_orientations(self.task, scene))  # as run_trial (grip_frames)
        self._scene_counter += 1
        frames = {"world": np.eye(4)}
        for obj in objects:
            pose = getattr(obj, "pose", None)
            if pose is not None and hasattr(pose, "homogeneous"):
                frames[obj.name] = np.asarray(pose.homogeneous)
        trial = TrialScene(self._scene_counter, seed, tuple(objects), frames, tuple(self.task.hands))
        return scene, world, _Controller(self, inner, trial), trial

    def _planner_kwargs(self) -> dict:
        """Live, the planner replans in its own worker as ``teleassist run --realtime`` does (where
        the assistant has one); otherwise in the tick (reproducible)."""
        import inspect

        from ..assistant import Assistant

        if "planner_worker" not in inspect.signature(Assistant).parameters:
            return {}
        from ..scenarios import runner

        return {"planner_worker": getattr(runner, "LIVE_PLANNER_WORKER", "thread") if self.realtime else "sync"}

    def run_trial(self, seed: int):
        """One trial from a new scene of ``seed``; returns ``(log, end_event)``."""
        from ..sim import run

        scene, world, controller, trial = self._build(seed)
        cond = self.task.conditions.get("nominal", {})
        target = self.task.impl.target_turn(self.task, scene, cond) if hasattr(self.task.impl, "target_turn") else None
        self._target_deg = None if target is None else round(math.degrees(float(target)), 1)
        self._box_z0: dict = {}
        self._scene = scene
        self._mode_changes: list = []
        op = self.operator
        op.new_trial()
        mode0 = self.assistant.mode
        self.trial = trial
        self._ready.set()
        header = {
            "task": self.task.name,
            "task_source": str(self.task.source),
            "mode": mode0,
            "condition": "console",
            "scene": scene.to_dict(),
            "tau_max": self.robot.tau_max.tolist(),
            "stiffness_unit_mass": self.assistant.m_eff,
            "controlled_hands": list(self.task.hands),
        }
        if target is not None:
            header["target_turn"] = float(target)

        def stop(obs) -> str | None:
            end = op.end_request
            return None if end is None else end["type"]

        try:
            log = run(world, controller, op, self.duration, seed=seed, stop=stop, progress=False, header=header, realtime=self.realtime)
        finally:
            close = getattr(self.assistant, "close", None)  # the planner's worker, where there is one
            if close is not None:
                close()
        lat = [k for _, k, _ in list(self.latencies) if k is not None]
        log.header["console"] = {
            "events": [[tick, ev] for tick, ev in op.events],
            "mode_changes": self._mode_changes,
            "rejected_messages": dict(self.rejected),
            "key_to_torque_ms_median": float(np.median(lat)) if lat else None,
            "realtime": self.realtime,
        }
        return log, op.end_request or {"type": "time_limit"}

    def _finish(self, log, seed: int, end: dict) -> dict:
        metrics = self.task.success(log, self._scene)
        summary = {
            "seed": seed,
            "end": end["type"],
            "success": bool(metrics.get("success")),
            "duration": float(log["t"][-1]) if len(log) else 0.0,
        }
        for key in ("final_angle_deg", "target_deg", "lift"):
            if key in metrics:
                summary[key] = float(metrics[key])
        if self.save:
            self.out.mkdir(parents=True, exist_ok=True)
            stem = f"{self.task.name}_console_{log.header['mode']}_seed{seed}_{len(self.trials) + 1}"
            path = log.save(self.out / f"{stem}.npz")
            clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else (v.item() if hasattr(v, "item") else v)) for k, v in metrics.items()}
            (self.out / f"{stem}_metrics.json").write_text(json.dumps(clean, indent=2, default=str))
            summary["log"] = str(path)
        self.logs.append(log)
        self.trials.append(summary)
        return summary

    def run(self, max_trials: int | None = None) -> None:
        """Trials until quit (or ``max_trials``); meant to be the body of the simulation thread.
        An exception ends the session and is kept in :attr:`error`."""
        seed = self.seed
        try:
            while True:
                log, end = self.run_trial(seed)
                self._finish(log, seed, end)
                if end["type"] == "quit" or (max_trials is not None and len(self.trials) >= max_trials):
                    break
                seed = end.get("seed") if end.get("seed") is not None else seed + 1
        except BaseException as err:  # the server reports it; the thread ends cleanly
            self.error = err
        finally:
            self._done.set()
            self._ready.set()

    # -- any thread ----------------------------------------------------------------------------

    def start(self) -> threading.Thread:
        """Run the session in a daemon thread; returns once the first trial is built."""
        thread = threading.Thread(target=self.run, name="teleassist-console-sim", daemon=True)
        thread.start()
        self._ready.wait()
        if self.error is not None:
            raise self.error
        return thread

    def stop(self, timeout: float = 60.0) -> None:
        """End the current trial (its log is saved) and the session."""
        self.operator.submit({"type": "quit"})
        self._done.wait(timeout)

    @property
    def done(self) -> bool:
        return self._done.is_set()
