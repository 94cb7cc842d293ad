"""Goal inference over a task's options: which way the operator wants the task done.

A task with options (the valve opened or closed, the box carried to the left or to the right place)
has one TP-GMM per option (:attr:`TaskModel.option_models`). The assistant keeps a posterior
``p(o | commands)`` over the options, updated at every control tick from the operator's commanded
hand positions ``x_op`` (after indexing: where the operator's command sends the hands) by recursive
Bayes:

    log p_t(o) = log p_{t-1}(o) + w_t · min(0, max(ℓ_t(o) − max_o' ℓ_t(o'), −ℓ_max) + δ),   normalised,

    ℓ_t(o) = log Σ_{k ∈ W(φ)} π_k N(x_op | μ_k^(o), Σ_k^(o) + σ_obs² I)

the likelihood of ``x_op`` under option o's components (position marginal, product over frames,
in the world) whose time centres lie in a window ``W(φ) = [φ − back, φ + ahead]`` around the
task's phase (the operator may lead or lag the model), equal weights in the window.

* ``w_t = (dt / τ_e) · (1 − ρ)``: every tick's likelihood counts ``dt / τ_e`` times (the commands at
  1 kHz are far from independent: one correlation time ``τ_e`` = 0.1 s counts as one observation),
  less for a device at rest (rest level ρ, :mod:`teleassist.assistant.operator_input`: a hand left
  on a still device says nothing about what the operator wants).
* ``δ`` = 1 nat: a dead zone, differences smaller than that do not count (the options' models of a
  shared motion, fitted on different data, differ by a fraction of a nat there).
* ``ℓ_max`` = 4 nats bounds what one observation can do (one wild command moves the log odds by at
  most 4 × dt/τ_e per tick: 40 nats/s), ``σ_obs`` = 1 cm (device noise, tremor) keeps the
  likelihood finite where the demonstrations spread by millimetres.
* Floor: no option falls below ``floor`` = 1 % (log odds bounded by ±4.6), so the posterior can
  change its mind within a bounded time when the operator does (about 0.2 s of clear evidence).
* Gate (off by default, ``gate`` = ∞): a command further than ``gate`` σ per dimension (RMS
  Mahalanobis distance, with σ_obs) from every option's components in the window is explained by
  none of them and would not count. The reacting person pulls the hands back 4–7 cm right after the
  grasp (2.4–4.6 σ away), and such a pull decided box_options want_left trials for the right place;
  but a gate of 2–3 σ also blocks the person's genuine push once the robot has gone some way along
  the other option (valve_options want_close, seed 0: the push down came at 4–6 σ with the valve
  at +50°): measured in closed loop, off was the better of the two (issue-12 options note).
* Only ticks with the link up and the clutch held count; otherwise the posterior is kept as it is
  (no forgetting towards the prior: an operator who chose and let go does not want the robot to
  change its mind while it finishes the chosen option).

The assistant plans with the *active* option: the prior's most likely one (ties: the first in the
task file's order) until another option's probability reaches ``decide`` = 0.9, then that one (a
hysteresis: at 50/50 nothing chatters). Blending the options' plans is not done: the options are
mutually exclusive (+90° and −90° average to a valve left where it was; a box carried half way).
Autonomous mode has no commands: it does the prior's option.

Where the options are the same motion (the approach and grasp of both valve options, the grasp of
both box options) their components coincide (the options' demonstrations are made in the same
scenes, :meth:`Task.option_task`), ℓ is the same and the posterior does not move: it moves where
the operator's commands follow one option's demonstrations and not the other's.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..frames import Frame

__all__ = ["OptionPosterior"]

#: components whose time centres are this close in phase count as the same instant (the options'
#: models are fitted apart: option 1's grasp hold may be centred 1e-4 after option 0's, which is
#: where the task waits; it is not a goal ahead)
_SAME = 0.01


class OptionPosterior:
    """The posterior over a model's options (mutable state of one run).

    Args:
        models: the options' plain :class:`~teleassist.assistant.model.TaskModel` (same hands).
        prior: (n,) prior probabilities (normalised here).
        control_dt: the tick's period [s].
        evidence_time: τ_e [s], see the module docstring; max_evidence: ℓ_max [nats]; margin: δ [nats];
        floor: smallest probability of an option; decide: the probability at which the active
        option changes; obs_std: σ_obs [m]; window: (back, ahead) of the phase window.
    """

    def __init__(
        self,
        models: Sequence,
        prior: np.ndarray | None,
        control_dt: float,
        evidence_time: float = 0.1,
        max_evidence: float = 4.0,
        floor: float = 0.01,
        decide: float = 0.9,
        obs_std: float = 0.01,
        margin: float = 1.0,
        gate: float = math.inf,
        window: tuple[float, float] = (0.05, 0.15),
        evidence: str = "position",
        length: float = 0.005,
        reach: float = 0.02,
    ) -> None:
        self.models = list(models)
        n = len(self.models)
        p = np.full(n, 1.0 / n) if prior is None or len(prior) != n else np.asarray(prior, float) / np.sum(prior)
        self.log_prior = np.log(p)
        self.dt = float(control_dt)
        self.evidence_time = float(evidence_time)
        self.max_evidence = float(max_evidence)
        self.floor = float(floor)
        self.decide = float(decide)
        self.obs_std = float(obs_std)
        self.margin = float(margin)
        self.gate = float(gate)
        self.window = (float(window[0]), float(window[1]))
        if evidence not in ("direction", "position"):
            raise ValueError(f"OptionPosterior: evidence: expected 'direction' or 'position', got {evidence!r}")
        self.mode = evidence
        self.length = float(length)
        self.reach = float(reach)
        self.D = 3 * len(self.models[0].hands)
        self._components: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        self.split = 1.0  # the phase where the options part (set_frames)
        self.reset()

    @property
    def n(self) -> int:
        return len(self.models)

    def reset(self) -> None:
        self.logp = self.log_prior - _logsumexp(self.log_prior)
        self.active = int(np.argmax(self.logp))  # ties: the first (np.argmax)
        self.loglik = np.zeros(self.n)  # the last tick's evidence min(0, ℓ(o) − max ℓ + δ) [nats] (0: none)
        self.evidence = False  # whether the last tick counted
        self.sigma = 0.0  # the last command's distance to the nearest option's component [σ per dimension]
        self.velocity = np.zeros(self.D)  # the device's velocity low-passed over τ_e [m/s] (direction evidence)

    @property
    def decided(self) -> bool:
        """Some option's probability has reached ``decide``."""
        return bool(np.max(self.logp) >= math.log(self.decide))

    @property
    def p(self) -> np.ndarray:
        """(n,) the options' probabilities."""
        return np.exp(self.logp)

    def set_frames(self, frames: Sequence[Frame]) -> None:
        """The scene's frames: the options' components in the world (position marginal), with
        σ_obs² I added, as (means (K, D) [m], precisions (K, D, D) [1/m²], log-normalisers (K,))."""
        comps = []
        for m in self.models:
            means, covs = m.tpgmm.in_world(frames)
            S = covs[:, : self.D, : self.D] + self.obs_std**2 * np.eye(self.D)
            P = np.linalg.inv(S)
            logdet = np.linalg.slogdet(S)[1]
            comps.append((means[:, : self.D].copy(), 0.5 * (P + np.swapaxes(P, -1, -2)), -0.5 * (logdet + self.D * math.log(2 * math.pi))))
        self._components = comps
        self.split = self._split_phase()

    def _split_phase(self, tolerance: float = 0.02) -> float:
        """The phase where the options part: the time centre of option 0's last shared component
        before the first one, after a shared one, that some other option does not share (its
        component nearest in time more than ``tolerance`` [m] away for some hand); 1 when they
        never part, 0 when they share none.

        "After a shared one": the options' first components (the start, spread by the
        demonstrations' start noise, 1.5 cm per axis for the valve) are fitted apart on different
        demonstrations and may differ by more than ``tolerance`` before the options come
        together: the valve's opening components differed by 2.2–2.8 cm in about half the scenes
        (0.5–0.6 σ), which put the split at phase 0 and held the whole approach there for
        ``option_hold`` (session-5 D, valve shared: decided at ~5 s, 1.2 s slower than teleop)."""
        m0, (means0, _, _) = self.models[0], self._components[0]
        t0 = np.asarray(m0.time_mean, float)
        order = np.argsort(t0)
        last = 0.0
        together = False
        H = self.D // 3
        for k in order:
            apart = False
            for m, (means, _, _) in zip(self.models[1:], self._components[1:]):
                j = int(np.argmin(np.abs(np.asarray(m.time_mean, float) - t0[k])))
                apart = apart or bool(np.max(np.linalg.norm((means[j] - means0[k]).reshape(H, 3), axis=1)) > tolerance)
            if apart and together:
                return last
            if not apart:
                together = True
                last = float(t0[k])
        return 1.0 if together else 0.0

    def log_likelihoods(self, x: np.ndarray, phase: float) -> np.ndarray:
        """ℓ(o) (n,) [nats] of the commanded hand positions ``x`` (D,) [m] at phase φ."""
        return self._evaluate(x, phase)[0]

    def _evaluate(self, x: np.ndarray, phase: float) -> tuple[np.ndarray, float]:
        """ℓ(o) (n,) and the smallest RMS Mahalanobis distance per dimension [σ] of ``x`` to any
        option's components in the window (with σ_obs² I added)."""
        if self._components is None:
            raise RuntimeError("OptionPosterior.set_frames(...) must be called first")
        lo, hi = phase - self.window[0], phase + self.window[1]
        out = np.empty(self.n)
        best = math.inf
        for i, (m, (means, P, c)) in enumerate(zip(self.models, self._components)):
            ks = np.flatnonzero((m.time_mean >= lo) & (m.time_mean <= hi))
            if ks.size == 0:  # (a window between two components' centres) the nearest in time
                ks = np.array([int(np.argmin(np.abs(m.time_mean - phase)))])
            d = x[None, :] - means[ks]
            q = np.einsum("ki,kij,kj->k", d, P[ks], d)
            best = min(best, float(q.min()))
            out[i] = _logsumexp(c[ks] - 0.5 * q) - math.log(ks.size)
        return out, math.sqrt(max(best, 0.0) / self.D)

    def goals(self, phase: float) -> np.ndarray:
        """(n, D) [m] where each option takes the hands next: the mean of its last component whose
        time centre lies in (φ + 0.01, φ + ahead] (none there: its first one after φ + 0.01; none:
        its last). Before the split (φ + 0.01 < split) the window ends at the split: there the
        options are one motion, and their goals beyond it would turn the approach to the shared
        grasp into evidence for whichever option's next goal happens to lie along it (session-5
        D, valve seed 8835529699773735067: p(open) 0.83 from the approach of a person who wanted
        to close)."""
        if self._components is None:
            raise RuntimeError("OptionPosterior.set_frames(...) must be called first")
        out = np.empty((self.n, self.D))
        hi = phase + self.window[1]
        before = phase + _SAME < self.split
        if before:
            hi = min(hi, self.split + _SAME)
        backs = None if before else self.backs(phase)
        H = self.D // 3
        for i, (m, (means, _, _)) in enumerate(zip(self.models, self._components)):
            tm = np.asarray(m.time_mean, float)
            ks = np.flatnonzero((tm > phase + _SAME) & (tm <= hi))
            if ks.size:
                k = int(ks[np.argmax(tm[ks])])
            else:
                after = np.flatnonzero(tm > phase + _SAME)
                k = int(after[np.argmin(tm[after])]) if after.size else int(np.argmax(tm))
            if backs is not None:
                # at the split the window's last component is the option's first few mm (the
                # turn's minimum-jerk start: 7–10 mm from the grasp, the two options' 1.8 cm apart,
                # valve seed 2297711745802710481): a goal that close to where the hands wait gives
                # a clear push a fraction of its speed as evidence (p 0.88 after a 3 cm push down,
                # decided only by a second one 0.9 s later). The goal is then the option's next
                # component further than ``reach`` from there, along the option's own time order.
                later = np.flatnonzero(tm > tm[k] + _SAME)
                for kk in [k] + [int(j) for j in later[np.argsort(tm[later])]]:
                    k = kk
                    if np.max(np.linalg.norm((means[k] - backs[i]).reshape(H, 3), axis=1)) >= self.reach:
                        break
            out[i] = means[k]
        return out

    def backs(self, phase: float, hands: np.ndarray | None = None) -> np.ndarray:
        """(n, D) [m] where each option had the hands before: the mean of its last component whose
        time centre is at or before min(φ, split) (the options' last common one once past it;
        none: its first). With ``hands`` (D,) [m] at or after the split: a point within ``reach``
        of the hands (for every hand) is no direction to go back in (the hands wait at the grasp,
        3 mm from it: a pull back to the pre-grasp standoff went *away* from it and read as 2.2
        nats per observation for the option whose first turn component lay to that side, valve
        seed 5484389480993454498), so the option's previous component further than ``reach`` from
        the hands is: a hand no further back than the standoff has not gone back."""
        if self._components is None:
            raise RuntimeError("OptionPosterior.set_frames(...) must be called first")
        out = np.empty((self.n, self.D))
        H = self.D // 3
        for i, (m, (means, _, _)) in enumerate(zip(self.models, self._components)):
            tm = np.asarray(m.time_mean, float)
            ks = np.flatnonzero(tm <= min(phase, self.split) + _SAME)
            if not ks.size:
                out[i] = means[int(np.argmin(tm))]
                continue
            ks = ks[np.argsort(tm[ks])[::-1]]  # latest first
            k = int(ks[0])
            if hands is not None and phase + _SAME >= self.split:
                x = np.asarray(hands, float).reshape(H, 3)
                for kk in ks:
                    k = int(kk)
                    if np.max(np.linalg.norm(means[k].reshape(H, 3) - x, axis=1)) >= self.reach:
                        break
            out[i] = means[k]
        return out

    def _progress(self, targets: np.ndarray, velocity: np.ndarray, hands: np.ndarray) -> np.ndarray:
        """τ_e Σ_h v_h · (g_h − x_h) / max(‖g_h − x_h‖, reach) / λ for each row g of ``targets``."""
        H = self.D // 3
        d = (targets - np.asarray(hands, float)[None, :]).reshape(targets.shape[0], H, 3)
        u = d / np.maximum(np.linalg.norm(d, axis=2, keepdims=True), self.reach)
        rate = np.einsum("ohj,hj->o", u, np.asarray(velocity, float).reshape(H, 3))  # [m/s]
        return self.evidence_time * rate / self.length

    def direction_likelihoods(self, velocity: np.ndarray, hands: np.ndarray, phase: float) -> np.ndarray:
        """ℓ(o) (n,) [nats per observation] of the device's velocity ``velocity`` (D,) [m/s] with the
        hands at ``hands`` (D,) [m]: ``τ_e Σ_h v_h · (g_oh − x_h) / max(‖g_oh − x_h‖, reach) / λ``,
        how far one correlation time of this motion goes towards option o's next goal, in units of λ."""
        return self._progress(self.goals(phase), velocity, hands)

    def back_likelihood(self, velocity: np.ndarray, hands: np.ndarray, phase: float) -> float:
        """The same for going back (max over the options' :meth:`backs`): an operator who pulls the
        hands back towards where the task just was ("not yet", "wait") wants no option more than
        another, although with opposite options that motion also points towards the other one."""
        return float(np.max(self._progress(self.backs(phase, hands), velocity, hands)))

    def update(
        self, x: np.ndarray | None, phase: float, weight: float = 1.0, velocity: np.ndarray | None = None,
        hands: np.ndarray | None = None,
    ) -> np.ndarray:
        """One tick: ``x`` the operator's commanded hand positions (D,) [m], ``None`` when there is
        no input (link down, clutch released): the posterior is kept. ``weight`` ∈ [0, 1] scales the
        tick's evidence (1 − the device's rest level). With direction evidence, ``velocity`` (D,)
        [m/s] is the device's velocity and ``hands`` (D,) [m] the measured hand positions (either
        ``None``: no evidence). Returns the probabilities (n,)."""
        self.evidence = x is not None and weight > 0 and self.n > 1
        if self.mode == "direction":
            self.evidence = self.evidence and velocity is not None and hands is not None
        if not self.evidence:
            self.loglik = np.zeros(self.n)
            self.velocity[:] = 0.0
            return self.p
        if self.mode == "direction":
            a = min(1.0, self.dt / self.evidence_time)
            self.velocity += a * (np.asarray(velocity, float) - self.velocity)
            ll = self.direction_likelihoods(self.velocity, hands, phase)
            if self.back_likelihood(self.velocity, hands, phase) >= ll.max():
                self.evidence = False  # the motion is best explained by going back: it says nothing
                self.loglik = np.zeros(self.n)
                return self.p
        else:
            ll, sigma = self._evaluate(np.asarray(x, float), phase)
            self.sigma = sigma
            if sigma > self.gate:  # a command none of the options explains: it says nothing about which
                self.evidence = False
                self.loglik = np.zeros(self.n)
                return self.p
        d = np.minimum(np.maximum(ll - ll.max(), -self.max_evidence) + self.margin, 0.0)
        self.loglik = d
        s = self.logp + (self.dt / self.evidence_time) * float(weight) * d
        s -= _logsumexp(s)
        s = np.maximum(s, math.log(self.floor))  # the floor, then renormalised (≤ floor stays ≈ floor)
        self.logp = s - _logsumexp(s)
        p = self.p
        best = int(np.argmax(p))
        if best != self.active and p[best] >= self.decide:
            self.active = best
        return p


def _logsumexp(a: np.ndarray) -> float:
    a = np.asarray(a, float)
    m = float(np.max(a))
    return m + math.log(float(np.sum(np.exp(a - m))))
