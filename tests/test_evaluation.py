"""The evaluation engine: seeds from the trial's identity, the same metrics on every executor,
resumable results (killed worker, killed client), sweeps over task-file keys, the report.

Cluster tests use 2 workers; the closed-loop trials are 1 s long, the engine's own mechanics
(kills, resume) use the synthetic trial (a sleep and metrics drawn from the seed).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from teleassist.errors import ConfigError, InputError
from teleassist.scenarios import load_task
from teleassist.scenarios.evaluation import Sweep, load_results, parse_sets, run_trials, trial_seed, wilson_interval

SYNTH = "teleassist.scenarios.evaluation:synthetic_trial"
# what differs between two runs of the same trial: where and when it ran, how long it took
VOLATILE = {"worker", "finished_at", "wall_time", "cpu_time", "setup_time", "log"}


def _same(a: dict, b: dict) -> bool:
    """Every non-volatile field exactly equal (NaN equal to NaN)."""
    ka, kb = set(a) - VOLATILE, set(b) - VOLATILE
    if ka != kb:
        return False
    for k in ka:
        x, y = a[k], b[k]
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y or type(x) is not type(y) and not (isinstance(x, (int, float)) and isinstance(y, (int, float))):
            return False
    return True


def _by_id(records):
    return {r["trial_id"]: r for r in records}


def test_seed_comes_from_the_trial_identity_not_from_the_order():
    ident = dict(task="valve_turn", robot="talos_upper", mode="shared", condition="nominal", params={"operator.latency": 0.1})
    s = trial_seed(0, ident, 3)
    assert isinstance(s, int) and 0 <= s < 2**63
    assert s == trial_seed(0, dict(reversed(list(ident.items()))), 3)  # key order is not identity
    assert s == trial_seed(0, {**ident, "params": {"operator.latency": 0.1}}, 3)
    assert s != trial_seed(0, ident, 4) and s != trial_seed(1, ident, 3)
    assert s != trial_seed(0, {**ident, "mode": "teleop"}, 3)
    assert s != trial_seed(0, {**ident, "params": {"operator.latency": 0.2}}, 3)
    assert trial_seed(0, {**ident, "params": {"x": 0}}, 0) == trial_seed(0, {**ident, "params": {"x": 0.0}}, 0)
    a = Sweep("valve_turn", modes=["teleop", "shared"], seeds=3, sets={"operator.latency": [0.0, 0.2]}).trials()
    b = Sweep("valve_turn", modes=["shared", "teleop"], seeds=3, sets={"operator.latency": [0.2, 0.0]}).trials()
    assert len(a) == 12 and {(t.trial_id, t.seed) for t in a} == {(t.trial_id, t.seed) for t in b}
    assert len({t.seed for t in a}) == 12
    plain = Sweep("valve_turn", modes=["teleop"], seeds=3, plain_seeds=True).trials()
    assert [t.seed for t in plain] == [0, 1, 2]


def test_overrides_are_validated_like_a_file():
    task = load_task("valve_turn")
    t = task.with_overrides({"operator.latency": 0.3, "conditions.scripted_noisy_delayed.noise": 0.02})
    assert t.operator_settings["latency"] == 0.3 and t.conditions["scripted_noisy_delayed"]["noise"] == 0.02
    assert task.operator_settings["latency"] == 0.0  # the original is untouched
    assert dict(t.overrides) == {"operator.latency": 0.3, "conditions.scripted_noisy_delayed.noise": 0.02}
    with pytest.raises(ConfigError, match=r"valve_turn\.toml: operator\.latncy: no such key"):
        task.with_overrides({"operator.latncy": 0.1})
    with pytest.raises(ConfigError, match=r"valve_turn\.toml: model\.n_components: expected an integer"):
        task.with_overrides({"model.n_components": 0})
    with pytest.raises(ConfigError, match=r"operator\.latency: expected a number"):
        task.with_overrides({"operator.latency": "slow"})
    assert task.with_overrides({"+operator.bias": [0.0, 0.0, 0.01]}).operator_settings["bias"] == [0.0, 0.0, 0.01]
    with pytest.raises(ConfigError, match="latency"):  # the operator's own checks, before any trial runs
        Sweep("valve_turn", modes=["teleop"], seeds=1, sets={"operator.latency": [-0.1]}).trials()


def test_set_values_parse_as_toml_and_grids_multiply():
    sets = parse_sets(["operator.latency=0,0.1,0.5", "conditions.dropout.dropouts=[[3.0, 5.0]],[[2.0, 6.0]]", "robot=talos"])
    assert sets == {
        "operator.latency": [0.0, 0.1, 0.5],
        "conditions.dropout.dropouts": [[[3.0, 5.0]], [[2.0, 6.0]]],
        "robot": ["talos"],
    }
    assert all(isinstance(v, float) for v in sets["operator.latency"])
    with pytest.raises(InputError):
        parse_sets(["operator.latency"])
    specs = Sweep("valve_turn", modes=["teleop", "shared"], seeds=2, sets={"operator.latency": [0.0, 0.1], "operator.noise": [0.0, 0.01, 0.02]}).trials()
    assert len(specs) == 2 * 2 * 3 * 2


def test_run_settings_are_swept_like_keys_and_reach_run_trial(monkeypatch):
    """``run.*`` keys are not task-file keys: checked at once, recorded as parameters, and given
    to run_trial as its keywords (the task itself is not overridden by them)."""
    from teleassist.scenarios import evaluation, runner

    specs = Sweep("valve_turn", modes=["autonomous"], seeds=1, plain_seeds=True,
                  sets={"run.planner_worker": ["sync", "thread"], "run.planner_latency": [0.02]}).trials()
    assert [dict(s.params)["run.planner_worker"] for s in specs] == ["sync", "thread"]
    assert specs[0].seed == specs[1].seed == 0  # plain seeds: the same scene in both cells (paired)
    for bad, msg in (({"run.planner": ["sync"]}, "unknown run setting"), ({"run.planner_worker": ["gpu"]}, "expected one of sync"),
                     ({"run.planner_latency": [-1.0]}, r"in \[0, 1\] s"), ({"run.realtime": ["yes"]}, "true or false")):
        with pytest.raises(InputError, match=msg):
            Sweep("valve_turn", modes=["autonomous"], seeds=1, sets=bad).trials()
    seen = {}

    class _Trial:
        metrics, log = {"success": True}, None

    def fake_run_trial(task, mode, seed, condition, **kw):
        seen.update(kw, task_overrides=dict(task.overrides) if hasattr(task, "overrides") else {})
        return _Trial()

    monkeypatch.setattr(runner, "run_trial", fake_run_trial)
    evaluation.teleassist_trial(specs[1])
    assert seen["planner_worker"] == "thread" and seen["planner_latency"] == 0.02
    assert not any(k.startswith("run.") for k in seen["task_overrides"])


def test_wilson_interval():
    lo, hi = wilson_interval(19, 20)
    assert lo == pytest.approx(0.7639, abs=1e-4) and hi == pytest.approx(0.9911, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


def test_closed_loop_metrics_identical_in_process_and_on_a_2_worker_local_cluster(tmp_path):
    sweep = Sweep("valve_turn", modes=["teleop", "shared"], seeds=1, sets={"operator.latency": [0.0, 0.2]}, duration=1.0)
    specs = sweep.trials()
    local = run_trials(specs, out=tmp_path / "inprocess")
    dask = run_trials(specs, out=tmp_path / "dask", cluster="local:2")
    assert not local.errors and not dask.errors and len(local.records) == len(dask.records) == 4
    a, b = _by_id(local.records), _by_id(dask.records)
    assert a.keys() == b.keys()
    for tid in a:
        assert _same(a[tid], b[tid]), (a[tid], b[tid])
    assert len({r["worker"] for r in dask.records}) == 2  # both workers ran trials
    # the metrics are the trial's own, as generic columns
    r = next(iter(a.values()))
    assert {"success", "peak_force", "max_torque_ratio", "qp_fallbacks", "set.operator.latency", "seed"} <= set(r)
    assert isinstance(r["seed"], int) and r["code_version"] and len(r["task_file_hash"]) == 64
    # an unsuccessful trial's log is kept, and reads back as the log the trial made
    from teleassist.scenarios.evaluation import _log_bytes, teleassist_trial
    from teleassist.sim.log import Log

    failed = next(r for r in local.records if not r["success"])
    kept = Log.load(tmp_path / "inprocess" / failed["log"])
    spec = next(s for s in specs if s.trial_id == failed["trial_id"])
    assert kept.equal(teleassist_trial(spec)[1]) and kept.equal(Log.load(tmp_path / "dask" / b[failed["trial_id"]]["log"]))
    assert _log_bytes(kept)[:2] == b"PK"
    # a rerun skips everything
    again = run_trials(specs, out=tmp_path / "inprocess")
    assert again.ran == 0 and again.skipped == 4


def test_a_local_process_pool_gives_the_same_records():
    specs = Sweep("valve_turn", modes=["teleop", "shared"], seeds=2, duration=0.05, trial_fn=SYNTH).trials()
    a = _by_id(run_trials(specs).records)
    b = _by_id(run_trials(specs, executor="process:2").records)
    assert a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)


def _alive(pid: int) -> bool:
    """Whether a process runs (a zombie, dead but not reaped by its new parent, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_killed_worker_s_or_trial_child_s_trial_is_retried(tmp_path):
    # a Dask worker runs each trial in its own child process (dask_trials="child", the default): a
    # child killed mid-trial is replaced and its trial rerun by the worker; a killed worker (its
    # child dies with it) has its trial rerun by Dask; no record lost, none twice, no orphan process
    specs = Sweep("valve_turn", modes=["teleop", "shared"], seeds=2, duration=1.0, trial_fn=SYNTH).trials()
    reference = _by_id(run_trials(specs).records)
    killed, seen = [], []
    inherited = os.environ.get("MALLOC_TRIM_THRESHOLD_")  # Dask's nannies would set 65536 here too

    def kill(spec, res):
        import dask
        from distributed import default_client

        from teleassist.scenarios import trial_child

        client = default_client()
        seen.append(client.run(trial_child.stats))
        if len(seen) not in (1, 3):
            return
        me = int(res["record"]["worker"].rsplit(":", 1)[1])  # the Dask worker (its child ran the trial)
        other = next(addr for addr, pid in client.run(os.getpid).items() if pid != me)
        if len(seen) == 1:
            # the engine's cluster settings reached the workers (LOCAL_CLUSTER_CONFIG): no trim
            # threshold set by Dask (only one inherited from this process), no statistical profiler
            env = client.run(lambda: (os.environ.get("MALLOC_TRIM_THRESHOLD_"), dask.config.get("distributed.worker.profile.enabled")))
            assert set(env.values()) == {(inherited, False)}, env
            (child,) = seen[-1][other]["pids"]
            os.kill(child, signal.SIGKILL)  # the other worker's child, in the middle of its trial (1 s)
        else:
            os.kill(client.run(os.getpid)[other], signal.SIGKILL)  # the other worker, in the middle of its trial
        killed.append(other)

    out = run_trials(specs, out=tmp_path / "r", cluster="local:2", on_result=kill)
    assert len(killed) == 2 and not out.errors and os.environ.get("MALLOC_TRIM_THRESHOLD_") == inherited
    # the killed child was replaced (at once if it was in a trial, at the worker's next trial if not)
    assert any(s[killed[0]]["died"] == 1 and s[killed[0]]["started"] == 2 for s in seen[1:3]), seen
    got = _by_id(out.records)
    assert got.keys() == reference.keys()
    assert all(_same(got[k], reference[k]) for k in got)
    assert len(load_results(tmp_path / "r")) == len(specs)
    children = {p for s in seen for w in s.values() for p in w["pids"]}
    assert len(children) >= 3 and not [p for p in children if _alive(p)], "a trial child outlived its worker or the cluster"


def test_a_killed_client_restarts_losing_and_duplicating_nothing(tmp_path):
    out = tmp_path / "sweep"
    cmd = [
        sys.executable, "-m", "teleassist", "sweep", "valve_turn", "--modes", "teleop,shared", "--seeds", "4",
        "--set", "operator.latency=0,0.1", "--duration", "0.25", "--trial-fn", SYNTH, "--out", str(out), "--quiet",
    ]  # fmt: skip
    env = dict(os.environ, TELEASSIST_FLUSH_EVERY="0.5")
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list((out / "trials").glob("part-*.parquet"))) < 2:
        time.sleep(0.1)
    p.send_signal(signal.SIGKILL)
    p.wait()
    first = load_results(out)
    assert 0 < len(first) < 16, "the client was killed before finishing"
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"{len(first)} already done" in r.stdout
    import pyarrow.parquet as pq

    rows = sum(pq.read_metadata(f).num_rows for f in (out / "trials").glob("part-*.parquet"))
    done = load_results(out)
    assert rows == len(done) == 16 and done["trial_id"].is_unique  # nothing lost, nothing twice on disk
    reference = _by_id(run_trials(Sweep("valve_turn", modes=["teleop", "shared"], seeds=4, sets={"operator.latency": [0.0, 0.1]}, duration=0.25, trial_fn=SYNTH).trials()).records)
    got = _by_id(done.to_dict("records"))
    assert got.keys() == reference.keys() and all(_same(got[k], reference[k]) for k in got)
    # the report: one HTML page with the table, the plots inside, the worst trials
    from teleassist.scenarios.report import write_report

    page = write_report(out).read_text()
    assert "success [95 % CI]" in page and "data:image/png;base64," in page and "Worst trials" in page
    assert (out / "report.md").is_file() and (out / "plots" / "success_vs_operator.latency.png").is_file()


def test_sweep_errors_are_one_line(capsys):
    from teleassist.cli import main

    assert main(["sweep", "valve_turn", "--set", "operator.latncy=0,1", "--out", "/nonexistent/never"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "valve_turn.toml: operator.latncy: no such key" in err[0]
