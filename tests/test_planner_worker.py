"""The planner off the tick: the hand-over's timing, and a planner that hangs or dies.

The robot is held at its start posture (q, q̇ fixed) so every tick is cheap and the plan's state is
what changes; the clock ``t`` is the tick's own (1 ms a tick), whatever the wall time.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from teleassist.assistant import Assistant, Planner
from teleassist.assistant.tick import PLAN_FRESH, PLAN_HOLD, PLAN_TAIL
from teleassist.robot import load_robot
from teleassist.scenarios import load_task
from teleassist.scenarios.runner import fit_model


def _assistant(valve, talos, valve_model, **kwargs):
    a = Assistant(valve_model, talos, mode="autonomous", **kwargs)
    a.set_frames(valve.sample_scene(np.random.default_rng(0)).frames)
    return a


def _bounded(out, robot):
    return bool(np.all(np.isfinite(out.tau)) and np.all(np.abs(out.tau) <= robot.tau_max * (1 + 1e-9)))


def test_sync_handover_gives_the_plan_at_the_tick_the_latency_ends(valve, talos, valve_model):
    """latency 3 ms, replans every 10 ticks: the plan asked for at t = 10 ms (from the state then)
    is used from t = 13 ms on; before that the tick runs on the plan of t = 0 (ages to 1e-12 s)."""
    a = _assistant(valve, talos, valve_model, planner_latency=0.003)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    t0s, ages = [], []
    for k in range(25):
        out = a.step(k * 1e-3, q, v)
        t0s.append(a.plan.t0)
        ages.append(float(out.internals["plan_age"]))
    assert np.allclose(t0s[:13], 0.0) and np.allclose(t0s[13:23], 0.010) and np.allclose(t0s[23:], 0.020)
    assert abs(ages[13] - 0.003) < 1e-12 and abs(ages[12] - 0.012) < 1e-12


class _HungPlanner(Planner):
    """Plans normally until ``hang`` is set, then blocks until ``release`` is set."""

    def __init__(self, base: Planner) -> None:
        super().__init__(base.model, base.k_range, base.gain_steps)
        self.hang, self.release = threading.Event(), threading.Event()

    def plan(self, *args, **kwargs):
        if self.hang.is_set():
            self.release.wait(30.0)
        return super().plan(*args, **kwargs)


class _DyingPlanner(Planner):
    def plan(self, *args, **kwargs):
        raise RuntimeError("planner crashed")


def _run(a, robot, k0, n, q, v):
    """n ticks from tick k0; returns the plan states and whether every torque was bounded."""
    states, ok = [], True
    for k in range(k0, k0 + n):
        out = a.step(k * 1e-3, q, v)
        states.append(int(out.internals["plan_state"]))
        ok &= _bounded(out, robot)
    return np.array(states), ok


def test_a_hung_planner_thread_degrades_to_the_tail_then_holds_then_recovers(valve, talos, valve_model):
    """The worker thread blocks: the plan ages past max_plan_age (50 ms) → tail; past the plan's end
    (horizon 2 s) → hold; every torque stays finite and within the limits. Released, fresh plans
    arrive again and the state goes back to fresh."""
    a = _assistant(valve, talos, valve_model, planner_worker="thread", max_plan_age=0.05)
    hung = _HungPlanner(a.planner)
    a.planner = hung
    a.reset()  # the hand-over is made with the assistant's planner
    a.set_frames(valve.sample_scene(np.random.default_rng(0)).frames)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    try:
        _, ok = _run(a, talos, 0, 30, q, v)
        hung.hang.set()
        states, ok2 = _run(a, talos, 30, 2300, q, v)
        assert ok and ok2
        assert PLAN_TAIL in states and states[-1] == PLAN_HOLD
        assert np.all(np.diff(states[states > PLAN_FRESH]) >= 0)  # tail, then hold, never back while hung
        hung.hang.clear()
        hung.release.set()
        deadline, k = time.monotonic() + 20.0, 2330
        while time.monotonic() < deadline:
            states, _ = _run(a, talos, k, 10, q, v)
            k += 10
            if states[-1] == PLAN_FRESH:
                break
        assert states[-1] == PLAN_FRESH
    finally:
        hung.release.set()
        a.close()


def test_a_dead_planner_thread_is_reported_and_the_hands_are_held(valve, talos, valve_model):
    a = _assistant(valve, talos, valve_model, planner_worker="thread", max_plan_age=0.05)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    a.step(0.0, q, v)  # the first plan is made in the tick
    a.planner = _DyingPlanner(a.model, a.k_range, a.planner.gain_steps)
    a._handover.planner = a.planner
    states, ok = _run(a, talos, 1, 2300, q, v)
    assert ok and states[-1] == PLAN_HOLD
    assert not a._handover.alive and "planner crashed" in a._handover.error
    a.close()


def test_a_killed_planner_process_is_reported_and_the_torques_stay_bounded(valve, talos, valve_model):
    a = _assistant(valve, talos, valve_model, planner_worker="process", max_plan_age=0.05)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    try:
        a.step(0.0, q, v)
        a._handover.process.kill()
        a._handover.process.join(5.0)
        states, ok = _run(a, talos, 1, 2300, q, v)
        assert ok and states[-1] == PLAN_HOLD
        assert not a._handover.alive and a._handover.error
    finally:
        a.close()


def test_a_process_worker_is_primed_before_the_first_tick(valve, talos, valve_model):
    """The child process's imports and kernels are paid for at construction: the worker is alive
    and idle when the first tick comes, and the first replan it is asked for (at tick 10) is the
    one it hands back, installed with its own start time (a fresh plan, not the primer's)."""
    a = _assistant(valve, talos, valve_model, planner_worker="process")
    try:
        assert a._handover.alive and not a._handover.busy and getattr(a._handover, "primed", False)
        q, v = talos.q_default.copy(), np.zeros(talos.nv)
        for k in range(11):
            a.step(k * 1e-3, q, v)
        deadline = time.monotonic() + 30.0
        while a.plan.t0 == 0.0 and time.monotonic() < deadline:  # the clock stands still: wait for the worker
            time.sleep(0.005)
            a.step(0.011, q, v)
        assert abs(a.plan.t0 - 0.010) < 1e-12 and a.plan_state == PLAN_FRESH
    finally:
        a.close()


def test_a_device_coming_to_rest_lowers_the_authority_without_a_step(valve, talos, valve_model):
    """Shared mode, the robot held at its start posture, an engaged device held still 3 cm from
    the hand: after the rest time (0.3 s) Σ_op grows by up to 1e4 within 0.2 s. The authority
    falls to below a tenth of what it was, but by at most 3 % of its value per tick (the operator's
    precision is low-passed over 50 ms: ≤ 2 % a tick; its covariance low-pass gave −47 % in one)."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a = _assistant(valve, talos, valve_model)
    a.set_mode("shared")
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    hand = a.hand_state(q, v)[:3]
    cmd = OperatorCommand.with_variance(0.0, {"right": HandCommand(hand + np.array([0.0, 0.0, 0.03]))}, 1e-6)
    auth = []
    for k in range(800):
        out = a.step(k * 1e-3, q, v, cmd)
        auth.append(float(out.internals["authority"]))
    auth = np.array(auth)
    before, after = auth[200:300].mean(), auth[-1]  # engaged and moving-free, then fully at rest
    assert before > 0.05 and after < 0.1 * before
    rel = np.abs(np.diff(auth[300:])) / np.maximum(auth[300:-1], 1e-12)
    assert rel.max() <= 0.03


_SCRIPT_WITHOUT_MAIN_GUARD = """
import numpy as np
from teleassist.assistant.worker import ProcessPlanning
ProcessPlanning(np.zeros(200_000))  # a 1.6 MB 'planner': far more than a pipe's buffer
print("constructed")
"""


def test_a_planner_process_that_dies_at_start_up_is_a_clear_error_not_a_hang(tmp_path):
    """A script without ``if __name__ == "__main__":`` re-runs itself in the spawned child, which
    dies at start-up. The parent must say so within seconds (it used to block for ever while
    multiprocessing wrote a large planner argument into a pipe nobody read)."""
    import subprocess
    import sys

    script = tmp_path / "no_guard.py"
    script.write_text(_SCRIPT_WITHOUT_MAIN_GUARD)
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "constructed" not in done.stdout
    assert "WorkerError" in done.stderr and '__name__ == "__main__"' in done.stderr


def test_the_process_worker_plans_exactly_what_the_tick_would_and_resends_frames_on_a_change(valve, talos, valve_model):
    """Jobs with the same frame objects go to the child without them (it keeps the last ones); the
    plans are bit for bit those of the planner in this process, and new frames reach the child."""
    from teleassist.assistant.worker import PlanJob, ProcessPlanning, run_job

    a = _assistant(valve, talos, valve_model, warm_up=False)
    other = valve.sample_scene(np.random.default_rng(1))
    a2 = _assistant(valve, talos, valve_model, warm_up=False)
    a2.set_frames(other.frames)
    zeta = a.hand_state(talos.q_default, np.zeros(talos.nv))
    jobs = [PlanJob(0.0, a.frames, zeta, 0.1, 1.0), PlanJob(0.02, a.frames, zeta, 0.2, 0.9), PlanJob(0.04, a2.frames, zeta, 0.2, 0.9)]
    w = ProcessPlanning(a.planner)
    try:
        for k, job in enumerate(jobs):
            w.submit(job)
            deadline = time.monotonic() + 60.0
            while (res := w.poll(job.t)) is None and w.alive and time.monotonic() < deadline:
                time.sleep(0.002)
            assert res is not None, w.error
            ref = run_job(a.planner, job).plan
            for name in ("zeta", "u", "Sigma_u", "K", "Dm"):
                assert np.array_equal(getattr(res.plan, name), getattr(ref, name)), (k, name)
                # and the same flags: the tick's compiled plan read is loaded for the in-process plan's
                # read-only zeta, u, Sigma_u; writeable ones compiled again inside ticks (1.6 s, no cache)
                assert getattr(res.plan, name).flags.writeable == getattr(ref, name).flags.writeable, (k, name)
        assert not res.plan.zeta.flags.writeable
        assert w._sent_frames[0] is a2.frames[0]
        assert not np.array_equal(run_job(a.planner, jobs[1]).plan.zeta, run_job(a.planner, jobs[2]).plan.zeta)  # the frames matter
    finally:
        w.close()
        a.close()
        a2.close()


def test_the_process_worker_advances_the_phase_exactly_as_the_tick_would(valve, talos, valve_model):
    """A job with ``advance``: the child advances the phase from the state the job carries (the
    hands 3 cm off the path) and plans from it; the advanced state (φ, rate, lag...) and the
    plan (through the shared buffer) are bit for bit those of Phase.advance + Planner.plan here."""
    from teleassist.assistant.phase import Phase
    from teleassist.assistant.worker import PlanJob, ProcessPlanning

    a = _assistant(valve, talos, valve_model, warm_up=False)
    zeta = a.hand_state(talos.q_default, np.zeros(talos.nv))
    zeta[:3] += np.array([0.0, 0.03, 0.0])
    ph = Phase(a.model, 0.2)
    ph.set_frames(a.frames)
    ph.rate, ph.t_last = 0.9, 0.0
    rate = ph.advance(0.02, zeta[: a.D], 1.0)
    ref = a.planner.plan(0.02, a.frames, zeta, ph.phase, rate, 1.0)
    w = ProcessPlanning(a.planner)
    try:
        w.submit(PlanJob(0.02, a.frames, zeta, 0.2, 0.9, None, 1.0, 0, advance=True, t_last=0.0))
        deadline = time.monotonic() + 60.0
        while (res := w.poll(0.02)) is None and w.alive and time.monotonic() < deadline:
            time.sleep(0.002)
        assert res is not None, w.error
        assert ph.phase > 0.2 and rate != 0.9 and res.phase_state == (ph.phase, rate, ph.progress_sigma, ph.lag, ph.across, ph.t_last)
        for name in ("zeta", "u", "Sigma_u", "K", "Dm", "raw_eig"):
            assert np.array_equal(getattr(res.plan, name), getattr(ref, name)), name
    finally:
        w.close()
        a.close()


def test_the_plan_arrays_the_process_worker_sends_are_the_plans_fields_in_order():
    """The poll builds a Plan positionally from the buffer's arrays (worker._PLAN_ARRAYS; a pose
    plan's: worker._POSE_PLAN_ARRAYS, the same then the pose fields)."""
    import dataclasses

    from teleassist.assistant.planner import Plan
    from teleassist.assistant.worker import _PLAN_ARRAYS, _POSE_PLAN_ARRAYS

    assert tuple(f.name for f in dataclasses.fields(Plan)) == ("t0",) + _POSE_PLAN_ARRAYS
    assert _POSE_PLAN_ARRAYS[: len(_PLAN_ARRAYS)] == _PLAN_ARRAYS


def test_the_executed_stiffness_is_the_same_with_and_without_its_source(valve, talos, valve_model):
    """executed_impedance(K, D, source) skips the comparison while the source (plan, gain index)
    is the one the executed stiffness was set equal to: over a sequence of sources (the same one
    again, the next gain step, another plan, back to a rate-limited one) it gives what the call
    without a source gives, bit for bit."""
    a = _assistant(valve, talos, valve_model, warm_up=False)
    b = _assistant(valve, talos, valve_model, warm_up=False)
    try:
        zeta = a.hand_state(talos.q_default, np.zeros(talos.nv))
        p1 = a.planner.plan(0.0, a.frames, zeta, 0.1, 1.0)
        p2 = a.planner.plan(0.02, a.frames, zeta, 0.5, 1.0)
        seq = [(p1, 0), (p1, 0), (p1, 1), (p1, 1), (p2, 0), (p2, 0), (p2, 0), (p1, 2), (p1, 2)] + [(p2, 1)] * 30
        limited = 0
        for plan, k in seq:
            K, D = a.executed_impedance(plan.K[k], plan.Dm[k], (plan, k))
            K_ref, D_ref = b.executed_impedance(plan.K[k], plan.Dm[k])
            assert np.array_equal(K, K_ref) and np.array_equal(D, D_ref), (k,)
            limited += not np.array_equal(K, plan.K[k])
        assert limited > 0  # the rate limit acted somewhere in the sequence (the source then is not settled)
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_a_workers_plan_is_read_in_one_tick_and_installed_at_the_start_of_the_next(valve, talos, valve_model, worker):
    """A plan the hand-over gives back in tick k (poll: the pipe, the notice, the copy out of the
    shared buffer) is installed at the start of tick k + 1, before that tick's QP step (no tick both
    reads a plan and installs it: together they were the slowest 1 % of talos_upper's ticks); the
    plan installed is the one read, and the job is still sent before the QP step of its tick."""
    a = _assistant(valve, talos, valve_model, planner_worker=worker)
    events = []  # (tick index, what)
    k_now = [0]
    orig_qp, h = a.qp.step, a._handover
    orig_submit, orig_poll, orig_install = h.submit, h.poll, a._install

    def qp_step(*args, **kw):
        events.append((k_now[0], "qp"))
        return orig_qp(*args, **kw)

    def submit(job):
        events.append((k_now[0], "submit"))
        return orig_submit(job)

    def poll(t):
        r = orig_poll(t)
        if r is not None:
            events.append((k_now[0], "read", r.plan))
        return r

    def install(result):
        events.append((k_now[0], "install", result.plan))
        return orig_install(result)

    a.qp.step, h.submit, h.poll, a._install = qp_step, submit, poll, install
    try:
        q, v = talos.q_default.copy(), np.zeros(talos.nv)
        for k in range(60):
            k_now[0] = k
            a.step(k * 1e-3, q, v)
            time.sleep(0.01)  # the worker finishes between ticks: each plan is read at the first poll
    finally:
        a.close()
    submits = [k for k, what, *_ in events if what == "submit"]
    reads = [(k, p[0]) for k, what, *p in events if what == "read"]
    installs = [(k, p[0]) for k, what, *p in events if what == "install"]
    assert len(submits) >= 4 and len(reads) >= 3
    for k in submits:  # the job sent in the tick's first part, as before
        mine = [what for kk, what, *_ in events if kk == k]
        assert "qp" in mine and mine.index("submit") < mine.index("qp"), mine
    for k, plan in reads:  # installed at the next tick, before its QP step, that very plan
        if (k + 1) % a.replan_ticks == 0:  # (unless the next tick sends a job: installed at once, as before)
            assert (k, plan) in [(kk, p) for kk, p in installs if p is plan]
            continue
        assert (k + 1, plan) in [(kk, p) for kk, p in installs if p is plan]
        nxt = [what for kk, what, *_ in events if kk == k + 1]
        assert nxt.index("install") < nxt.index("qp"), nxt
    late = [k for k, _ in reads if (k + 1) % a.replan_ticks != 0]
    assert late and not set(late) & set(k for k, _ in installs)
    assert not set(submits) & set(k for k, _ in installs)  # no tick both sends a job and installs a plan


def test_ctrl_c_to_the_process_group_leaves_the_planner_process_to_the_run(valve, talos, valve_model):
    """A terminal's Ctrl-C reaches every process of the group; the child must leave the shutdown to the
    run (on ecad187 it died with a KeyboardInterrupt traceback: `teleassist run --realtime`, SIGINT)."""
    import os
    import signal

    a = _assistant(valve, talos, valve_model, planner_worker="process", max_plan_age=0.05)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    try:
        a.step(0.0, q, v)
        os.kill(a._handover.process.pid, signal.SIGINT)
        time.sleep(0.5)
        assert a._handover.process.is_alive()
        states, ok = _run(a, talos, 1, 600, q, v)
        assert ok and a._handover.alive and not a._handover.error and states[-1] == PLAN_FRESH
    finally:
        a.close()
