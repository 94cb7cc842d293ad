"""The learned task: the TP-GMM, its time model over the phase, the gripper per component, the
settings from the task file, and its file format (``.npz`` arrays + a JSON header, no pickle)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import InputError
from ..files import load_npz, save_npz
from ..frames import StateLayout
from .held import WELD_LEAVE_DISTANCE, WELD_LEAVE_TRUST, WELD_ON_PLANE

__all__ = ["TaskModel"]


@dataclass
class TaskModel:
    """A learned task: the TP-GMM, its time model, the gripper per component and the settings.

    Attributes:
        tpgmm: fitted :class:`teleassist.learn.TPGMM` over the state ``[x_1..x_H, ẋ_1..ẋ_H]``.
        time_prior, time_mean, time_var: (K,) the components' Gaussians over the phase φ ∈ [0, 1].
        grip: (K,) mean gripper state of each component (1 closed, 0 open).
        hands: the robot hands the state is about, in order.
        frame_names: the frames, in the TP-GMM's order.
        dt: step of the demonstrations and of the MPC [s]; duration: nominal task duration [s].
        horizon, replan_every, control_weight, progress_tolerance, operator_variance, ramp_time:
            from the task file's ``[model]`` and ``[sharing]`` tables.
        grasp_speed: the hands' speed below which the gripper may change [m/s] (a grasp closes on
            a hand at rest relative to the handle; a release waits for the turn to be over).
        grip_wait: how far past a gripper change the phase may run while the gripper has not
            changed yet [s of the nominal task].
        stiffness_rate: largest relative change of the executed stiffness per control tick.
        command_filter_hz: corner frequency [Hz] of the filter on the operator's command (0: off;
            :class:`~teleassist.assistant.operator_input.OperatorReader`'s ``filter_hz``).
        yield_to_operator: shared mode widens the model's covariance along a persistent
            disagreement (:mod:`teleassist.assistant.intent`); off by default (see issue 12's note).
        weld_leave_distance [m], weld_on_plane [m], weld_leave_trust: shared mode with a welded
            object: when a command leaves it (:class:`teleassist.assistant.held.WeldLeave`; the
            ``[sharing]`` keys of the same names).
        options: names of the task's options (empty: one way to do the task). With options, the
            model holds one plain TaskModel per option (``option_models``, same order, each fitted
            on that option's demonstrations) and the fields above are option 0's (so code that
            knows no options sees a valid model); ``option_prior`` (n,) their prior probabilities.
    """

    tpgmm: Any
    time_prior: np.ndarray
    time_mean: np.ndarray
    time_var: np.ndarray
    grip: np.ndarray
    hands: tuple[str, ...]
    frame_names: tuple[str, ...]
    dt: float
    duration: float
    horizon: int = 80
    replan_every: int = 20
    control_weight: float = 0.05
    progress_tolerance: tuple[float, float] = (2.0, 4.0)
    min_rate: float = 0.2
    max_rate: float = 1.0
    load_compensation: float = 0.0
    operator_variance: float = 4.0
    ramp_time: float = 0.5
    task_name: str = ""
    grasp_speed: float = 0.02
    grip_wait: float = 0.15
    stiffness_rate: float = 0.04
    yield_to_operator: bool = False
    option_evidence: str = "position"
    held_orientation_gain: float = 1.0
    option_hold: float = 0.0
    command_filter_hz: float = 8.0
    weld_leave_distance: float = WELD_LEAVE_DISTANCE
    weld_on_plane: float = WELD_ON_PLANE
    weld_leave_trust: float = WELD_LEAVE_TRUST
    options: tuple[str, ...] = ()
    option_prior: np.ndarray | None = None
    option_models: tuple["TaskModel", ...] = ()
    pose_tpgmm: Any = None

    @property
    def orientation(self) -> bool:
        """Whether the model's hands are poses (position and orientation: :attr:`pose_tpgmm`)."""
        return self.pose_tpgmm is not None

    @property
    def n_options(self) -> int:
        """How many options the model holds (1: a task without options)."""
        return max(1, len(self.options))

    def option_model(self, i: int) -> "TaskModel":
        """The plain model of option ``i`` (the model itself for a task without options)."""
        return self.option_models[i] if self.option_models else self

    @classmethod
    def fit_options(cls, task: Any, demos: dict) -> "TaskModel":
        """One model per option of ``task`` (``demos``: option name → its demonstrations), combined:
        one TP-GMM per option, each a normal LQT's targets when the assistant plans with it."""
        import dataclasses

        names = tuple(task.options)
        if set(demos) != set(names):
            raise InputError(f"demos: expected demonstrations of the options {list(names)}, got {sorted(demos)}")
        models = tuple(cls.fit(task.option_task(n), demos[n]) for n in names)
        return dataclasses.replace(
            models[0], task_name=task.name, options=names, option_prior=np.asarray(task.option_prior, float), option_models=models
        )

    @property
    def layout(self) -> StateLayout:
        return StateLayout(len(self.hands), 3, 2)

    @property
    def n_components(self) -> int:
        return int(self.time_mean.shape[0])

    @classmethod
    def fit(cls, task: Any, demos: Sequence[Any]) -> "TaskModel":
        """Learn a task's model from its demonstrations (``task.demonstrations(...)`` or recorded)."""
        from ..learn import TPGMM, TimeModel

        ms = task.model
        demos = list(demos)
        oriented = bool(demos) and all(hasattr(d, "manifold_demonstration") for d in demos)
        pose_tpgmm = None
        if oriented:
            from ..manifold import ManifoldTPGMM, pose_manifold
            from .pose import POSE_FIT_STEP, pose_reg, position_marginal, separate_position_orientation

            H = len(task.hands)
            wrong = [d.n_hands for d in demos if getattr(d, "n_hands", 1) != H]
            if wrong:
                raise InputError(f"demos: oriented demonstrations of {wrong[0]} hand(s); the task has {H} hands {list(task.hands)}")
            fit_demos = [d.subsampled(POSE_FIT_STEP) for d in demos]
            pose_tpgmm = ManifoldTPGMM(pose_manifold(H, velocities=True), ms.n_components, reg=pose_reg(ms.reg, H)).fit(
                [d.manifold_demonstration(f"demo {i}") for i, d in enumerate(fit_demos)]
            )
            if ms.pose_coupling == "separate":
                pose_tpgmm = separate_position_orientation(pose_tpgmm, H)
            tpgmm = position_marginal(pose_tpgmm, H, ms.reg_vector(3 * H), ms.init)
            tm = TimeModel.fit(pose_tpgmm)
            h = pose_tpgmm.responsibilities
            grip_samples = np.concatenate([np.asarray(d.grip, float) for d in fit_demos])
        else:
            if getattr(task, "orientation", False):
                raise InputError(
                    f"task {task.name!r} has orientation = true: its model is learned from demonstrations with the hands' "
                    "orientation (teleassist.scenarios.oriented.OrientedDemonstration: task.oriented_demonstrations(...))"
                )
            tpgmm = TPGMM(ms.n_components, init=ms.init, reg=ms.reg_vector(3 * len(task.hands))).fit(demos)
            tm = TimeModel.fit(tpgmm)
            h = tpgmm.responsibilities
            grip_samples = np.concatenate([np.asarray(getattr(d, "grip", np.zeros(d.n_steps))) for d in demos])
        grip = (h @ grip_samples) / np.maximum(h.sum(axis=1), 1e-300)
        duration = float(np.mean([d.t[-1] - d.t[0] for d in demos]))
        return cls(
            tpgmm=tpgmm,
            time_prior=np.asarray(tm.priors, float),
            time_mean=np.asarray(tm.means, float),
            time_var=np.asarray(tm.variances, float),
            grip=grip,
            hands=tuple(task.hands),
            frame_names=tuple(task.frame_names),
            dt=ms.dt,
            duration=duration,
            horizon=ms.horizon,
            replan_every=ms.replan_every,
            control_weight=ms.control_weight,
            progress_tolerance=tuple(ms.progress_tolerance),
            min_rate=ms.min_rate,
            max_rate=ms.max_rate,
            load_compensation=ms.load_compensation,
            operator_variance=task.sharing.operator_variance,
            ramp_time=task.sharing.ramp_time,
            command_filter_hz=task.sharing.command_filter_hz,
            task_name=task.name,
            grasp_speed=ms.grasp_speed,
            grip_wait=ms.grip_wait,
            stiffness_rate=ms.stiffness_rate,
            yield_to_operator=task.sharing.yield_to_operator,
            weld_leave_distance=task.sharing.weld_leave_distance,
            weld_on_plane=task.sharing.weld_on_plane,
            weld_leave_trust=task.sharing.weld_leave_trust,
            option_evidence=ms.option_evidence,
            held_orientation_gain=ms.held_orientation_gain,
            option_hold=ms.option_hold,
            pose_tpgmm=pose_tpgmm,
        )

    # -- phase → components ---------------------------------------------------------------------

    def _log_weights(self, phase: np.ndarray) -> np.ndarray:
        """(K, P) log of the components' time weights π_k N(φ | μ_k^φ, σ_k^φ²) at the phases (P,)."""
        phi = np.asarray(phase, float).reshape(-1)
        # the per-component constants (log π_k, ½ log 2π σ_k²) once per model, not every tick: the
        # same expressions in the same order (bit-identical); recomputed if the arrays are replaced
        c = self.__dict__.get("_log_weight_terms")
        if c is None or c[0] is not self.time_prior or c[1] is not self.time_mean or c[2] is not self.time_var:
            with np.errstate(divide="ignore"):
                c = (self.time_prior, self.time_mean, self.time_var, np.log(self.time_prior)[:, None],
                     self.time_mean[:, None], self.time_var[:, None], 0.5 * np.log(2 * np.pi * self.time_var)[:, None])
            self.__dict__["_log_weight_terms"] = c
        return c[3] - 0.5 * (phi[None, :] - c[4]) ** 2 / c[5] - c[6]

    def sequence(self, phase: float, T: int, rate: float = 1.0) -> np.ndarray:
        """State sequence s (T,) from phase φ over T steps of dt at ``rate`` × the nominal speed."""
        phis = np.clip(phase + rate * np.arange(T) * self.dt / self.duration, 0.0, 1.0)
        return np.argmax(self._log_weights(phis), axis=0)

    def sequence_weights(self, phase: float, T: int, rate: float = 1.0, limit: float = 1.0) -> np.ndarray:
        """Soft state sequence (K, T): the time-based responsibilities ``h_k(φ_t)`` of the components
        over T steps of dt from φ at ``rate`` × the nominal speed, the phases held at ``limit``
        (where the gripper must change before the task goes on). Columns sum to 1."""
        phis = np.clip(phase + rate * np.arange(T) * self.dt / self.duration, 0.0, min(1.0, max(phase, limit)))
        lw = self._log_weights(phis)
        w = np.exp(lw - lw.max(axis=0))
        return w / w.sum(axis=0)

    def grip_changes(self, n: int = 2001) -> tuple[np.ndarray, np.ndarray]:
        """Phases where the expected gripper state crosses 0.5, and the state after each (1 closed,
        0 open), from :meth:`grip_at` on a grid of ``n`` phases."""
        phis = np.linspace(0.0, 1.0, n)
        lw = self._log_weights(phis)
        w = np.exp(lw - lw.max(axis=0))
        g = (self.grip @ w) / w.sum(axis=0) > 0.5
        idx = np.flatnonzero(np.diff(g.astype(int)) != 0) + 1
        return phis[idx], g[idx].astype(float)

    def grip_at(self, phase: float) -> float:
        """Expected gripper state at phase φ (time-based responsibilities × components' grip)."""
        lw = self._log_weights(np.array([phase]))[:, 0]
        w = np.exp(lw - lw.max())
        return float(w @ self.grip / w.sum())

    # -- persistence ----------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Save as ``.npz`` (arrays + a JSON header; no pickle)."""
        import json

        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        t = self.tpgmm
        header = dict(
            hands=list(self.hands),
            frame_names=list(self.frame_names),
            dt=self.dt,
            duration=self.duration,
            horizon=self.horizon,
            replan_every=self.replan_every,
            control_weight=self.control_weight,
            progress_tolerance=list(self.progress_tolerance),
            min_rate=self.min_rate,
            max_rate=self.max_rate,
            load_compensation=self.load_compensation,
            operator_variance=self.operator_variance,
            ramp_time=self.ramp_time,
            command_filter_hz=self.command_filter_hz,
            task_name=self.task_name,
            grasp_speed=self.grasp_speed,
            grip_wait=self.grip_wait,
            stiffness_rate=self.stiffness_rate,
            yield_to_operator=self.yield_to_operator,
            weld_leave_distance=self.weld_leave_distance,
            weld_on_plane=self.weld_on_plane,
            weld_leave_trust=self.weld_leave_trust,
            option_evidence=self.option_evidence,
            held_orientation_gain=self.held_orientation_gain,
            option_hold=self.option_hold,
            reg=float(t.reg) if np.ndim(t.reg) == 0 else np.asarray(t.reg, float).tolist(),
            init=t.init,
        )
        arrays = self._arrays()
        if self.pose_tpgmm is not None:
            p = self.pose_tpgmm
            header.update(orientation=True, pose_reg=float(p.reg) if np.ndim(p.reg) == 0 else np.asarray(p.reg, float).tolist(),
                          pose_dt=float(p.dt))
            arrays.update(pose_priors=p.priors, pose_means=p.means, pose_covariances=p.covariances)
        if self.options:
            header.update(options=list(self.options), option_prior=np.asarray(self.option_prior, float).tolist())
            for i, m in enumerate(self.option_models):
                arrays.update({f"option{i}_{k}": v for k, v in m._arrays().items()})
                header[f"option{i}_duration"] = m.duration
        save_npz(path, dict(header=np.array(json.dumps(header)), **arrays), compressed=False)
        return path

    def _arrays(self) -> dict:
        t = self.tpgmm
        return dict(priors=t.priors, means=t.means, covariances=t.covariances, time_prior=self.time_prior,
                    time_mean=self.time_mean, time_var=self.time_var, grip=self.grip)

    @classmethod
    def load(cls, path: str | Path) -> "TaskModel":
        import json

        path = Path(path)
        z = load_npz(path, "model file (.npz from `teleassist fit`)")
        try:
            header = json.loads(str(z["header"]))
            keys = ("priors", "means", "covariances", "time_prior", "time_mean", "time_var", "grip")
            arrays = {k: np.asarray(z[k]) for k in keys}
            model = cls._from_saved(header, arrays)
            if header.get("orientation"):
                import dataclasses

                from .pose import pose_tpgmm_from_parameters

                pose = pose_tpgmm_from_parameters(
                    len(model.hands), np.asarray(z["pose_priors"]), np.asarray(z["pose_means"]), np.asarray(z["pose_covariances"]),
                    reg=header["pose_reg"], dt=float(header.get("pose_dt", "nan")),
                )
                if pose.n_components != model.n_components:
                    raise ValueError(f"pose model of {pose.n_components} components, position model of {model.n_components}")
                model = dataclasses.replace(model, pose_tpgmm=pose)
            if header.get("options"):
                import dataclasses

                subs = tuple(
                    dataclasses.replace(
                        cls._from_saved(header, {k: np.asarray(z[f"option{i}_{k}"]) for k in keys}),
                        duration=float(header[f"option{i}_duration"]),
                    )
                    for i in range(len(header["options"]))
                )
                model = dataclasses.replace(
                    model, options=tuple(header["options"]), option_prior=np.asarray(header["option_prior"], float), option_models=subs
                )
            for m in (model, *model.option_models):
                m._check_saved()
            return model
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{path}: not a teleassist model file ({type(err).__name__}: {err})") from None

    def _check_saved(self) -> None:
        """Raise :class:`InputError` naming the first field of a loaded model that no fit writes: a
        file is input. Without these checks a hand-edited or damaged file ran: a NaN ``grip`` never
        closed the gripper, all-zero priors or ``replan_every`` 0 ran without a word, a NaN or
        negative ``time_var`` or ``dt`` 0 failed mid-run with an error naming no file (ecad187). The
        bounds are the task file's for the same keys (``scenarios.task``)."""
        K = self.n_components
        for name in ("time_prior", "time_mean", "time_var", "grip"):
            a = np.asarray(getattr(self, name))
            if a.shape != (K,) or not np.all(np.isfinite(a)):
                raise InputError(f"{name}: expected {K} finite numbers (one per component), got shape {a.shape}"
                                 + ("" if a.shape != (K,) else f" with {int(np.sum(~np.isfinite(a)))} not finite"))
        if np.any(self.time_var <= 0):
            raise InputError(f"time_var: expected variances > 0, got {self.time_var.min()!r}")
        if np.any(self.time_prior < 0) or not self.time_prior.sum() > 0:
            raise InputError("time_prior: expected weights >= 0, not all 0")
        if np.any(self.grip < -1e-9) or np.any(self.grip > 1 + 1e-9):  # (a fit's weighted means of 0/1 samples: 1 + round-off)
            raise InputError(f"grip: expected gripper states in [0, 1], got {self.grip.min()!r} .. {self.grip.max()!r}")
        tp = self.tpgmm
        if not tp.priors.sum() > 0:
            raise InputError("priors: expected weights >= 0, not all 0")
        if not self.hands or not all(isinstance(h, str) for h in self.hands) or len(set(self.hands)) != len(self.hands):
            raise InputError(f"hands: expected distinct hand names, got {list(self.hands)!r}")
        if tp.dim != 6 * len(self.hands) or tp.n_frames != len(self.frame_names):
            raise InputError(f"means: expected (P, K, 6 H) = ({len(self.frame_names)}, {K}, {6 * len(self.hands)}) for the frames "
                             f"{list(self.frame_names)} and hands {list(self.hands)}, got {tp.means.shape}")
        if self.pose_tpgmm is not None and self.pose_tpgmm.means.shape[0] != tp.n_frames:
            raise InputError(f"pose_means: expected {tp.n_frames} frames as the position model, got {self.pose_tpgmm.means.shape[0]}")
        if self.pose_tpgmm is not None and not np.asarray(self.pose_tpgmm.priors).sum() > 0:
            raise InputError("pose_priors: expected weights >= 0, not all 0")
        positive = ("dt", "duration", "control_weight", "operator_variance", "grasp_speed", "stiffness_rate", "weld_leave_distance")
        nonneg = ("load_compensation", "ramp_time", "command_filter_hz", "grip_wait", "weld_on_plane", "option_hold")
        for name in positive + nonneg:
            v = getattr(self, name)
            if not (math.isfinite(v) and (v > 0 if name in positive else v >= 0)):
                raise InputError(f"{name}: expected a finite number {'> 0' if name in positive else '>= 0'}, got {v!r}")
        checks = (
            ("horizon", self.horizon >= 2, "an integer >= 2"),
            ("replan_every", self.replan_every >= 1, "an integer >= 1"),
            ("progress_tolerance", len(self.progress_tolerance) == 2 and 0 < self.progress_tolerance[0] < self.progress_tolerance[1] < math.inf,
             "0 < low < high"),
            ("min_rate", 0 < self.min_rate <= 1, "a fraction in (0, 1]"),
            ("max_rate", 1 <= self.max_rate <= 2, "a number in [1, 2]"),
            ("held_orientation_gain", 0 < self.held_orientation_gain <= 1, "a fraction in (0, 1]"),
            ("weld_leave_trust", 1 <= self.weld_leave_trust < math.inf, "a finite number >= 1"),
            ("option_evidence", self.option_evidence in ("position", "direction"), "'position' or 'direction'"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise InputError(f"{name}: expected {expected}, got {getattr(self, name)!r}")
        if self.options:
            prior = np.asarray(self.option_prior, float)
            if prior.shape != (len(self.options),) or not np.all(np.isfinite(prior)) or np.any(prior < 0) or not prior.sum() > 0:
                raise InputError(f"option_prior: expected {len(self.options)} finite weights >= 0, not all 0, got {prior.tolist()!r}")

    @classmethod
    def _from_saved(cls, header: dict, arrays: dict) -> "TaskModel":
        from ..learn import TPGMM

        tp = TPGMM.from_parameters(
            arrays["priors"], arrays["means"], arrays["covariances"], dt=float(header["dt"]), reg=header["reg"], init=header["init"]
        )
        return cls(
            tpgmm=tp,
            time_prior=arrays["time_prior"],
            time_mean=arrays["time_mean"],
            time_var=arrays["time_var"],
            grip=arrays["grip"],
            hands=tuple(header["hands"]),
            frame_names=tuple(header["frame_names"]),
            dt=float(header["dt"]),
            duration=float(header["duration"]),
            horizon=int(header["horizon"]),
            replan_every=int(header["replan_every"]),
            control_weight=float(header["control_weight"]),
            progress_tolerance=tuple(header["progress_tolerance"]),
            min_rate=float(header.get("min_rate", 0.2)),
            max_rate=float(header.get("max_rate", 1.0)),
            load_compensation=float(header.get("load_compensation", 0.0)),
            operator_variance=float(header["operator_variance"]),
            ramp_time=float(header["ramp_time"]),
            command_filter_hz=float(header.get("command_filter_hz", 8.0)),
            task_name=header.get("task_name", ""),
            grasp_speed=float(header.get("grasp_speed", 0.02)),
            grip_wait=float(header.get("grip_wait", 0.15)),
            stiffness_rate=float(header.get("stiffness_rate", 0.04)),
            yield_to_operator=bool(header.get("yield_to_operator", False)),
            weld_leave_distance=float(header.get("weld_leave_distance", WELD_LEAVE_DISTANCE)),
            weld_on_plane=float(header.get("weld_on_plane", WELD_ON_PLANE)),
            weld_leave_trust=float(header.get("weld_leave_trust", WELD_LEAVE_TRUST)),
            option_evidence=str(header.get("option_evidence", "position")),
            held_orientation_gain=float(header.get("held_orientation_gain", 1.0)),
            option_hold=float(header.get("option_hold", 0.0)),
        )
