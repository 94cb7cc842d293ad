"""``teleassist`` command line.

``teleassist run <task> [--robot R] [--mode teleop|autonomous|shared] [--operator scripted|
recorded:<log>|udp:<port>] [--condition C] [--seed S] [--out DIR] [--replay] [--live] [--plots]``,
``teleassist demos <task>``, ``teleassist fit <task>``, ``teleassist evaluate <task>``,
``teleassist sweep <task> --modes teleop,shared --seeds 50 --set operator.latency=0,0.1``,
``teleassist report <results>``, ``teleassist robots``, ``teleassist tasks``,
``teleassist replay <log>``, ``teleassist bench``,
``teleassist console <task>`` (a browser page to drive the robot yourself).

Errors are one readable line (``teleassist: error: <file>: <field>: <problem>``) and exit code 2;
``--debug`` shows the traceback instead. A run ends with 3 when the QP fell back at most ticks, 4
when the robot fell or the simulation diverged (its log up to then is saved), 5 when a long run's log
could not be spilled to the temporary directory (a full disk: the run stops there, its log kept) or
saved in --out (then saved to <tmp>/teleassist-rescue/ and the end line says so), 130 / 143 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import ConfigError, InputError, TeleassistError

__all__ = ["main"]


class CLIError(TeleassistError):
    """A problem with the command line itself (bad option value, missing file)."""


def _out_dir(args: argparse.Namespace, task: str) -> Path:
    """The output directory, created and proved writable now (not after a long run)."""
    from .files import check_writable

    out = Path(args.out) if args.out else Path("runs") / task
    try:
        return check_writable(out)
    except InputError as err:
        raise CLIError(f"--out: {err}") from None


def _keep_previous(out: Path, stem: str) -> str | None:
    """Move the files of an earlier run with the same name to ``<stem>.<n>*`` (the smallest free n),
    so the new run takes the canonical names without destroying the old one; returns the new stem."""
    old = [p for p in out.glob(f"{stem}*") if p.name[len(stem):] in (".npz", ".html", "_metrics.json", "_plots")]
    if not old:
        return None
    n = 1
    while any((out / f"{stem}.{n}{p.name[len(stem):]}").exists() for p in old):
        n += 1
    for p in old:
        p.rename(out / f"{stem}.{n}{p.name[len(stem):]}")
    return f"{stem}.{n}"


def _positive_duration(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a time [s], got {text!r}") from None
    if not (math.isfinite(x) and x >= 1e-3):
        raise argparse.ArgumentTypeError(f"expected a finite time of at least one control tick (0.001 s), got {text!r}")
    return x


def _count(text: str) -> int:
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if x < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {x}")
    return x


def _operator(spec: str | None, task, scene, rng, condition: str, seed: int = 0):
    """Build the operator named on the command line (``None`` → the condition's own operator).

    ``reacting | scripted | passive | absent`` replace the condition's kind of operator (same scene,
    same seeded generator as the trial would use)."""
    from .scenarios.task import OPERATOR_KINDS

    if spec is None or spec == "task":
        return None
    if spec in OPERATOR_KINDS:
        r = np.random.default_rng(seed)
        sc = task.sample_scene(r, task.conditions.get(condition, {}).get("scene", "in"))
        return task.operator(sc, r, condition, kind=spec)
    if spec.startswith("recorded:"):
        from .sim import Log, RecordedOperator

        path = Path(spec.split(":", 1)[1])
        if not path.is_file():
            raise CLIError(f"--operator: no log file {path}")
        try:
            return RecordedOperator(Log.load(path))
        except InputError as err:
            raise CLIError(f"--operator: {err}") from None
    if spec.startswith("udp:"):
        from .sim import UDPOperator

        try:
            port = int(spec.split(":", 1)[1])
        except ValueError:
            raise CLIError(f"--operator: expected udp:<port>, got {spec!r}") from None
        if not 0 <= port <= 65535:
            raise CLIError(f"--operator: a UDP port is 0 (any free one) to 65535, got {port}")
        try:
            op = UDPOperator(port=port, hands=tuple(task.hands))
        except OSError as err:
            raise CLIError(f"--operator: cannot listen on UDP port {port} ({err.strerror or err})") from None
        print(f"teleassist: listening for the operator on UDP port {op.port}", file=sys.stderr, flush=True)
        return op
    raise CLIError(f"--operator: expected task, reacting, scripted, passive, absent, recorded:<log> or udp:<port>, got {spec!r}")


def cmd_run(args: argparse.Namespace) -> int:
    from .assistant import TaskModel
    from .robot import load_robot
    from .scenarios import load_task
    from .scenarios.runner import fit_model, run_trial
    from .scenarios.task import OPERATOR_KINDS
    from .sim import stop_on_signals

    task = load_task(args.task)
    if args.set:
        from .scenarios.evaluation import parse_sets

        sets = parse_sets(args.set)
        for k, v in sets.items():
            if len(v) != 1:
                raise CLIError(f"--set {k}: run takes one value, got {len(v)} (sweep takes lists)")
        task = task.with_overrides({k: v[0] for k, v in sets.items()})
    if args.condition not in task.conditions:
        raise CLIError(f"--condition: unknown {args.condition!r}; {task.name} has {sorted(task.conditions)}")
    robot = load_robot(args.robot or task.robot)
    out = _out_dir(args, task.name)
    model = TaskModel.load(args.model) if args.model else fit_model(task)
    rng = np.random.default_rng(args.seed)
    scene_rng = np.random.default_rng(args.seed)
    scene = task.sample_scene(scene_rng, task.conditions.get(args.condition, {}).get("scene", "in"))
    operator = _operator(args.operator, task, scene, rng, args.condition, args.seed)
    if args.mode == "autonomous" and args.operator in OPERATOR_KINDS:
        operator = None  # no simulated operator in the loop
    live = None
    try:
        if args.live:
            from .viz.replay import LiveViewer

            live = LiveViewer(robot, task.objects(scene))
            live.__enter__()
        t0 = time.perf_counter()
        with stop_on_signals():  # Ctrl-C / SIGTERM: end the run, save what was done, mark it interrupted
            trial = run_trial(
                task,
                args.mode,
                args.seed,
                args.condition,
                robot=robot,
                model=model,
                duration=args.duration,
                progress=True if sys.stderr.isatty() else False,
                operator=operator,
                realtime=args.realtime or (operator is not None and args.operator.startswith("udp:")),
                planner_worker=args.planner,
                planner_latency=args.planner_latency,
                rt_priority=args.rt_priority,
                observer=(lambda obs: live.update(obs)) if live is not None else None,
            )
        wall = time.perf_counter() - t0
    finally:
        if live is not None:
            live.__exit__(None, None, None)
        if operator is not None and hasattr(operator, "close"):
            operator.close()
    log = trial.log
    interrupted = log.header.get("interrupted")
    stem = f"{task.name}_{args.mode}_{args.condition}_seed{args.seed}"
    kept = None if args.force else _keep_previous(out, stem)
    log_path, rescued = _save_or_rescue(log, out / f"{stem}.npz")
    if rescued:
        out = log_path.parent  # the metrics go with the log
    files = [log_path]
    if args.replay and not interrupted and not rescued:
        from .viz.replay import static_html

        files.append(static_html(log, out / f"{stem}.html", fps=args.fps, robot=robot))
    if args.plots and not interrupted and not rescued:
        from .viz.plots import plot_log

        files += plot_log(log, out / f"{stem}_plots")
    m = trial.metrics
    _write_text(out / f"{stem}_metrics.json", json.dumps(_jsonable(m), indent=2))
    n_ticks = max(1, len(log))
    fallbacks = int(m.get("qp_fallbacks", 0))
    if interrupted:
        verdict = f"INTERRUPTED by {interrupted} at {float(log['t'][-1]):.2f} s (partial log)"
    elif log.header.get("log_write_error"):
        verdict = (f"STOPPED at {float(log['t'][-1]):.2f} s: the log's spill to the temporary directory failed "
                   f"({log.header['log_write_error']}; every tick up to then kept)")
    elif log.header.get("fell"):
        verdict = f"failure ({log.header['diverged']}; log up to then kept)"
    elif log.header.get("diverged"):
        verdict = f"failure (the simulation diverged: {log.header['diverged']}; log up to then kept)"
    else:
        verdict = "success" if m["success"] else f"failure ({m['reason']})"
    detail = (
        f"valve {m['final_angle_deg']:.1f}° of {m['target_deg']:.1f}°"
        if "final_angle_deg" in m
        else f"box lifted {100 * m.get('lift', float('nan')):.1f} cm"
    )
    health = [f"QP fallbacks {fallbacks} of {n_ticks} ticks"]
    op_spec = log.header.get("operator") if isinstance(log.header.get("operator"), dict) else {}
    if op_spec.get("kind") == "UDPOperator":
        rejected = ", ".join(f"{k} {v}" for k, v in op_spec.get("rejected", {}).items() if v) or "none"
        health.append(f"UDP port {op_spec.get('port')}: {op_spec.get('accepted', 0)} accepted, rejected: {rejected}")
    rt = log.header.get("realtime")
    if rt:
        health.append(
            f"real time: fell behind at {rt['late_ticks']} ticks (worst {1e3 * rt['max_late']:.0f} ms)"
            if rt["late_ticks"] else "real time: kept up"
        )
    if kept:
        health.append(f"previous run kept as {kept}.*")
    if rescued:
        health.append(f"LOG NOT WRITTEN to --out ({rescued}): saved to {log_path} instead")
    print(
        f"{task.name} [{args.mode}, {args.condition}, seed {args.seed}]: {verdict}; {detail}; "
        f"peak force {m['peak_force']:.1f} N; {'; '.join(health)}; {m['duration']:.1f} s simulated in {wall:.1f} s; "
        f"files in {out}/ ({', '.join(p.name for p in files[:3])}{', ...' if len(files) > 3 else ''})"
    )
    rt = log.header.get("realtime")
    if rt and rt.get("ticks"):
        lat = rt["device_latency_ms"]
        print(
            f"realtime: {rt['ticks']} ticks, {rt['deadline_misses']} deadline misses, jitter p99 "
            f"{rt['jitter_ms']['p99']:.3f} ms, tick work p99 {rt['work_ms']['p99']:.3f} ms"
            + (f", device-to-torque p99 {lat['p99']:.3f} ms ({lat['messages']} messages)" if lat.get("messages") else "")
        )
    if interrupted:
        return 130 if interrupted == "SIGINT" else 143
    if log.header.get("log_write_error") or rescued:
        return 5
    if log.header.get("diverged"):
        return 4
    if fallbacks > 0.5 * n_ticks:
        print(
            f"teleassist: error: the QP controller fell back to its safe command at {fallbacks} of {n_ticks} ticks "
            "(the run did not do what was asked; see qp_ok in the log)",
            file=sys.stderr,
        )
        return 3
    return 0


def _save_or_rescue(log, path: Path) -> tuple[Path, str | None]:
    """Save the run's log at ``path``; when that fails (a full disk: ``--out`` is checked writable before
    the run, not for space) save it to ``<tmp>/teleassist-rescue/`` instead: ``(where, why --out
    failed)``. On ecad187 a full ``--out`` lost the run with "error: [Errno 28] No space left on device".
    Both failing: one error naming both places."""
    import tempfile

    try:
        return log.save(path), None
    except OSError as err:
        why = f"{path}: {err.strerror or err}"
        rescue = Path(tempfile.gettempdir()) / "teleassist-rescue"
        try:
            rescue.mkdir(parents=True, exist_ok=True)
            return log.save(rescue / path.name), why
        except OSError as err2:
            raise OSError(f"{why}; and {rescue}: {err2.strerror or err2}: the run's log could not be saved") from None


def _write_text(path: Path, text: str) -> None:
    """Write a small text file atomically (temporary file + rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, (np.floating, np.integer)):
            v = v.item()
        if isinstance(v, float) and not np.isfinite(v):
            v = None
        out[k] = v
    return out


def cmd_demos(args: argparse.Namespace) -> int:
    from .scenarios import load_task
    from .scenarios.demofile import save_demonstrations

    task = load_task(args.task)
    demos = task.demonstrations(args.n, np.random.default_rng(args.seed))
    out = _out_dir(args, task.name)
    path = save_demonstrations(demos, out / f"{task.name}_demos.npz")
    print(f"{task.name}: {len(demos)} demonstrations ({sum(d.n_steps for d in demos)} samples) written to {path}")
    if args.plots:
        from .viz.plots import plot_demonstrations

        png = plot_demonstrations(demos, out / f"{task.name}_demos.png")
        print(f"plot: {png}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from .assistant import TaskModel
    from .scenarios import load_task
    from .scenarios.demofile import demonstrations_from_log, load_demonstrations

    task = load_task(args.task)
    if args.demos is not None:
        if not args.demos:
            raise CLIError("--demos: expected at least one demonstrations file or run log (.npz); without --demos the scripted demonstrations are used")
        sources = [Path(p) for p in args.demos]
        demos = []
        for p in sources:
            if not p.is_file():
                raise CLIError(f"--demos: no file {p}")
            try:
                with np.load(p, allow_pickle=False) as z:
                    files = z.files
            except Exception:  # any damage: empty, truncated, not a zip
                raise CLIError(f"--demos: {p} is not a readable demonstrations file or run log (.npz)") from None
            demos += demonstrations_from_log(task, p) if "hand_pos" in files else load_demonstrations(p, task)
    elif task.options:  # one TP-GMM per option, each from its own scripted demonstrations
        by_option = {o: task.option_task(o).demonstrations(args.n, np.random.default_rng(args.seed)) for o in task.options}
        demos = [d for ds in by_option.values() for d in ds]
    else:
        demos = task.demonstrations(args.n, np.random.default_rng(args.seed))
    if task.options and not args.demos:
        model = TaskModel.fit_options(task, by_option)
    elif task.options:
        raise CLIError(f"--demos: {task.name} has options {list(task.options)}; fitting it from recorded demonstrations is not supported yet")
    else:
        model = TaskModel.fit(task, demos)
    out = _out_dir(args, task.name)
    path = model.save(Path(args.model_out) if args.model_out else out / f"{task.name}_model.npz")
    tp = model.tpgmm
    print(
        f"{task.name}: TP-GMM K={tp.n_components}, P={tp.n_frames}, {len(demos)} demonstrations, "
        f"{tp.n_iter} EM iterations, mean log-likelihood {tp.log_likelihood[-1]:.2f}; model written to {path}"
    )
    return 0


def _executor_args(args: argparse.Namespace) -> dict:
    if args.jobs and (args.cluster or args.scheduler):
        raise CLIError("--jobs (a local process pool) and --cluster/--scheduler (Dask) exclude each other")
    if args.cluster and args.scheduler:
        raise CLIError("--cluster starts a cluster, --scheduler joins one: give one of them")
    if args.cluster and not (args.cluster.startswith("local:") and args.cluster[6:].isdigit() and int(args.cluster[6:]) > 0):
        raise CLIError(f"--cluster: expected local:N (N workers), got {args.cluster!r}")
    executor = f"process:{args.jobs}" if args.jobs else "inprocess"
    return dict(executor=executor, cluster=args.cluster, scheduler=args.scheduler, dask_trials=args.dask_trials)


def _sweep_info(args: argparse.Namespace, sweep) -> dict:
    from dataclasses import asdict

    info = asdict(sweep)
    info["command"] = " ".join(["teleassist", *sys.argv[1:]]) if sys.argv else ""
    return info


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .scenarios.evaluation import Sweep, evaluation_rows, run_trials
    from .scenarios.runner import format_option_table, format_orientation_table, format_table, split_rows

    sweep = Sweep(
        args.task,
        modes=args.modes.split(","),
        conditions=args.conditions.split(",") if args.conditions else None,
        seeds=args.seeds,
        robot=args.robot,
        root_seed=args.root_seed,
        plain_seeds=args.plain_seeds,
        log_every=0 if args.results is None else 10,
    )
    specs = sweep.trials()
    result = run_trials(
        specs, out=args.results, progress=args.verbose or sys.stderr.isatty(), sweep_info=_sweep_info(args, sweep), **_executor_args(args)
    )
    rows = evaluation_rows(result.records, f" ({args.robot})" if args.robot else "")
    reacting, scripted = split_rows(rows)
    parts = []
    if reacting:
        parts.append("Reacting operator (simulated person in closed loop), passive and absent:\n\n" + format_table(reacting))
    if scripted:
        parts.append("Scripted operator (open loop):\n\n" + format_table(scripted))
    if format_option_table(rows):
        parts.append("Options (the option the operator wanted; autonomous: the one it chose):\n\n" + format_option_table(rows))
    if format_orientation_table(rows):
        parts.append("Orientation (tasks with the hands as poses):\n\n" + format_orientation_table(rows))
    table = "\n\n".join(parts)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    return 1 if result.errors else 0


def _sigterm_as_interrupt() -> None:
    """SIGTERM unwinds like Ctrl-C: the finished records are written and the cluster is closed."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def cmd_sweep(args: argparse.Namespace) -> int:
    from .scenarios.evaluation import Sweep, parse_sets, run_trials
    from .scenarios.task import load_task

    task = load_task(args.task)
    out = Path(args.out) if args.out else Path("runs") / task.name / "sweep"
    sweep = Sweep(
        args.task,
        modes=args.modes.split(","),
        conditions=args.conditions.split(","),
        seeds=args.seeds,
        sets=parse_sets(args.set or []),
        robot=args.robot,
        root_seed=args.root_seed,
        duration=args.duration,
        plain_seeds=args.plain_seeds,
        log_every=args.log_every,
        trial_fn=args.trial_fn,
    )
    specs = sweep.trials()
    t0 = time.perf_counter()
    _sigterm_as_interrupt()
    result = run_trials(specs, out=out, progress=not args.quiet, sweep_info=_sweep_info(args, sweep), **_executor_args(args))
    print(
        f"{task.name}: {len(specs)} trials ({result.ran} run now, {result.skipped} already done, "
        f"{len(result.errors)} failed) in {time.perf_counter() - t0:.0f} s; results in {out}/trials/"
    )
    if args.report:
        from .scenarios.report import write_report

        print(f"report: {write_report(out)}")
    if result.errors:
        print(f"{len(result.errors)} trials raised (tracebacks in {out}/errors/); run the same command again to retry them", file=sys.stderr)
        return 1
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from .scenarios.report import write_report

    path = write_report(args.results, out=args.out, replays=args.replays)
    print(f"report written to {path}")
    return 0


def cmd_robots(args: argparse.Namespace) -> int:
    from .robot import list_robots, load_robot

    for name in list_robots():
        try:
            r = load_robot(name)
            print(f"{name:14s} {r.nv:3d} joints, hands {', '.join(h.name for h in r.hands)}  {r.description}")
        except (ConfigError, InputError, OSError) as err:  # list what ships even when one file is broken
            print(f"{name:14s} (invalid: {err})")
    return 0


def cmd_tasks(args: argparse.Namespace) -> int:
    from .scenarios import list_tasks, load_task

    for name in list_tasks():
        try:
            t = load_task(name)
            print(f"{name:16s} robot {t.robot}, hands {', '.join(t.hands)}, frames {', '.join(t.frame_names)}: {t.description}")
        except ConfigError as err:
            print(f"{name:16s} (invalid: {err})")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from .sim import Log
    from .viz.replay import static_html

    path = Path(args.log)
    if not path.is_file():
        raise CLIError(f"no log file {path}")
    log = Log.load(path)
    out = Path(args.html) if args.html else path.with_suffix(".html")
    static_html(log, out, fps=args.fps)
    print(f"replay written to {out} ({out.stat().st_size / 1e6:.1f} MB)")
    if args.plots:
        from .viz.plots import plot_log

        pngs = plot_log(log, out.with_suffix("").as_posix() + "_plots")
        print(f"{len(pngs)} plots written next to it")
    return 0


def cmd_console(args: argparse.Namespace) -> int:
    from .assistant import TaskModel
    from .console.devices import SpaceMouse, udp_bridge
    from .console.server import ConsoleServer, is_loopback
    from .console.session import ConsoleSession
    from .scenarios import load_task

    task = load_task(args.task)
    if not is_loopback(args.host):
        if not args.allow_remote:
            raise CLIError(f"--host: {args.host} is not a loopback address; pass --allow-remote to let other machines drive the robot")
        print(f"teleassist: warning: the console listens on {args.host}: anyone who reaches this port can drive the robot", file=sys.stderr)
    bridge = udp_bridge(args.udp, task.hands) if args.udp is not None else None
    session = ConsoleSession(
        task,
        robot=args.robot,
        mode=args.mode,
        seed=args.seed,
        out=_out_dir(args, task.name),
        duration=args.duration,
        model=TaskModel.load(args.model) if args.model else None,
        speed=args.speed,
        bridge=bridge,
    )
    server = ConsoleServer(session, host=args.host, port=args.port, allow_remote=args.allow_remote, mesh_cell=args.mesh_cell)
    mouse = SpaceMouse(session.operator) if args.device == "spacemouse" else None

    def ready(url: str) -> None:
        print(f"teleassist console: {task.name} [{args.mode}] at {url} (hold Space and use W/A/S/D/E/Q; Ctrl-C ends and saves the log)", flush=True)
        if mouse is not None:
            mouse.start()
        if bridge is not None:
            print(f"teleassist console: UDP JSON bridge on 127.0.0.1:{bridge.port}", flush=True)

    try:
        server.serve(on_ready=ready)
    except KeyboardInterrupt:
        pass
    finally:
        for _ in range(3):  # a second Ctrl-C while the trial ends must not lose its log
            try:
                server.stop()
                break
            except KeyboardInterrupt:
                continue
        if mouse is not None:
            mouse.close()
        if bridge is not None:
            bridge.close()
    for tr in session.trials:
        print(f"trial seed {tr['seed']}: {'success' if tr['success'] else 'not done'} ({tr['end']}, {tr['duration']:.1f} s); log {tr.get('log')}")
    if session.error is not None:
        raise session.error
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    root = Path(__file__).resolve().parents[2] / "benchmarks"
    scripts = sorted(root.glob("*.py")) if root.is_dir() else []
    if not scripts:
        raise CLIError(f"no benchmarks found in {root} (run from a source checkout)")
    if args.only:
        wanted = [w for w in args.only.split(",") if w]
        unknown = [w for w in wanted if w not in {s.stem for s in scripts}]
        if unknown or not wanted:
            raise CLIError(f"--only: unknown benchmark {unknown[0] if unknown else args.only!r}; there are {[s.stem for s in scripts]}")
    rc = 0
    for s in scripts:
        if args.only and s.stem not in args.only.split(","):
            continue
        print(f"## {s.stem}", flush=True)
        cmd = [sys.executable, str(s)] + (["--quick"] if args.quick else [])
        rc |= subprocess.call(cmd)
    return rc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleassist", description="Whole-body teleoperation assistant (TP-GMM + multi-frame MPC + QP).")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run one closed-loop trial of a task in the headless simulator")
    r.add_argument("task", help="task name (see `teleassist tasks`) or path to a task TOML")
    r.add_argument("--robot", help="robot name or TOML (default: the task's)")
    r.add_argument("--mode", default="shared", choices=["teleop", "autonomous", "shared"])
    r.add_argument(
        "--operator",
        default="task",
        help="task (the condition's own) | reacting | scripted | passive | absent | recorded:<log.npz> | udp:<port>",
    )
    r.add_argument("--condition", default="nominal", help="an evaluation condition of the task file")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--duration", type=_positive_duration, default=None, help="time limit [s] (default: the task's)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted task-file key (repeatable)")
    r.add_argument("--model", help="a model saved by `teleassist fit` (default: learn from scripted demos)")
    r.add_argument("--out", help="output directory (default: runs/<task>); an earlier run of the same name is kept as <name>.<n>.*")
    r.add_argument("--force", action="store_true", help="overwrite an earlier run of the same name instead of keeping it")
    r.add_argument("--replay", action="store_true", help="write the self-contained HTML replay")
    r.add_argument("--fps", type=float, default=25.0, help="frame rate of the replay [1/s]")
    r.add_argument("--live", action="store_true", help="show a live meshcat view while it runs")
    r.add_argument("--plots", action="store_true", help="write PNG plots of the run")
    r.add_argument("--realtime", action="store_true",
                   help="pace the loop to the wall clock (absolute 1 ms deadlines; on with udp:); misses, jitter, device latency logged")
    r.add_argument("--planner", choices=["sync", "thread", "process"], default=None,
                   help="the planner's worker (default: sync in simulation, process with --realtime)")
    r.add_argument("--planner-latency", type=float, default=0.0,
                   help="with --planner sync: hand the plan over this long after it is asked for [s] (default 0)")
    r.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="with --realtime: run the loop under SCHED_FIFO priority N (Linux, root or a realtime group)")
    r.set_defaults(func=cmd_run)

    d = sub.add_parser("demos", help="generate scripted demonstrations of a task")
    d.add_argument("task")
    d.add_argument("--n", type=_count, default=None)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out")
    d.add_argument("--plots", action="store_true")
    d.set_defaults(func=cmd_demos)

    f = sub.add_parser("fit", help="learn a task's model (from scripted demos, demo files or run logs)")
    f.add_argument("task")
    f.add_argument("--demos", nargs="*", help="demonstration files (.npz from `demos`) or run logs to learn from")
    f.add_argument("--n", type=_count, default=None)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--out")
    f.add_argument("--model-out", help="where to write the model (default: <out>/<task>_model.npz)")
    f.set_defaults(func=cmd_fit)

    def executor_options(sp: argparse.ArgumentParser) -> None:
        g = sp.add_argument_group("executor (default: in this process)")
        g.add_argument("--jobs", type=int, default=None, help="a local process pool of N workers")
        g.add_argument("--cluster", help="local:N: a Dask LocalCluster of N single-threaded workers")
        g.add_argument("--scheduler", help="tcp://HOST:PORT: join an existing Dask cluster")
        g.add_argument(
            "--dask-trials", choices=("child", "thread"), default="child",
            help="how a Dask worker runs a trial: in its own child process (default; the worker's event loop off the trial's process) or in the worker's thread",
        )  # fmt: skip
        sp.add_argument("--root-seed", type=int, default=0, help="the sweep's seed (every trial's is spawned from it)")
        sp.add_argument("--plain-seeds", action="store_true", help="seed = replicate index (the tables measured before the engine)")
        sp.add_argument("--robot", help="robot for every trial (default: the task's)")

    e = sub.add_parser("evaluate", help="seeded trials per mode and condition, as a markdown table")
    e.add_argument("task")
    e.add_argument("--modes", default="teleop,autonomous,shared")
    e.add_argument("--conditions", default=None, help="comma-separated (default: all of the task file's)")
    e.add_argument("--seeds", type=_count, default=5, help="number of seeds per cell (>= 1)")
    e.add_argument("--out", help="also write the table to this file")
    e.add_argument("--results", help="also keep the trials as a dataset in this directory (resumable)")
    e.add_argument("--verbose", action="store_true", help="progress bar even when stderr is not a terminal")
    executor_options(e)
    e.set_defaults(func=cmd_evaluate)

    sw = sub.add_parser("sweep", help="a grid of seeded trials over task-file keys, written to a dataset (resumable)")
    sw.add_argument("task")
    sw.add_argument("--modes", default="teleop,shared")
    sw.add_argument("--conditions", default="nominal", help="comma-separated conditions of the task file")
    sw.add_argument("--seeds", type=_count, default=20, help="replicates per cell (>= 1)")
    sw.add_argument(
        "--set", action="append", metavar="KEY=V1,V2,...", help="a dotted task-file key and its values (repeat: grids multiply; +KEY adds a key); run.planner_worker=sync,thread,process, run.planner_latency=S, run.realtime=true set how the trial runs"
    )
    sw.add_argument("--duration", type=float, default=None, help="time limit of every trial [s] (default: the task's)")
    sw.add_argument("--out", help="results directory (default: runs/<task>/sweep)")
    sw.add_argument("--log-every", type=int, default=10, help="keep the log of one replicate in N (unsuccessful trials: always; 0: never)")
    sw.add_argument("--report", action="store_true", help="write the report when the sweep is done")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.add_argument("--trial-fn", default="teleassist.scenarios.evaluation:teleassist_trial", help=argparse.SUPPRESS)
    executor_options(sw)
    sw.set_defaults(func=cmd_sweep)

    rep = sub.add_parser("report", help="an HTML report of a sweep's results (table, plots, worst trials)")
    rep.add_argument("results", help="a results directory written by sweep or evaluate --results")
    rep.add_argument("--out", help="output file (default: <results>/report.html)")
    rep.add_argument("--replays", type=int, default=3, help="HTML replays written for the worst trials that have a log")
    rep.set_defaults(func=cmd_report)

    sub.add_parser("robots", help="list the shipped robot configurations").set_defaults(func=cmd_robots)
    sub.add_parser("tasks", help="list the shipped tasks").set_defaults(func=cmd_tasks)

    rp = sub.add_parser("replay", help="write the HTML replay (and plots) of a saved run log")
    rp.add_argument("log")
    rp.add_argument("--html", help="output file (default: next to the log)")
    rp.add_argument("--fps", type=float, default=25.0)
    rp.add_argument("--plots", action="store_true")
    rp.set_defaults(func=cmd_replay)

    c = sub.add_parser("console", help="drive the robot yourself from a local browser page (live view, keys, gamepad)")
    c.add_argument("task")
    c.add_argument("--robot", help="robot name or TOML (default: the task's)")
    c.add_argument("--mode", default="shared", choices=["teleop", "autonomous", "shared"], help="starting mode (switch on the page)")
    c.add_argument("--port", type=int, default=8765, help="port of the page and its WebSocket (0: any free port)")
    c.add_argument("--host", default="127.0.0.1", help="address to listen on (default loopback only)")
    c.add_argument("--allow-remote", action="store_true", help="allow a non-loopback --host (prints a warning)")
    c.add_argument("--seed", type=int, default=0, help="seed of the first scene (each new scene: the next)")
    c.add_argument("--duration", type=float, default=90.0, help="time limit of one trial [s] (then a new scene)")
    c.add_argument("--speed", type=float, default=0.2, help="hand target speed at full key/stick deflection [m/s]")
    c.add_argument("--device", default="keyboard", choices=["keyboard", "spacemouse"], help="spacemouse: also read a 6-DoF mouse (pyspacemouse)")
    c.add_argument("--udp", type=int, default=None, metavar="PORT", help="also accept the UDP JSON bridge on this port")
    c.add_argument("--mesh-cell", type=float, default=0.0, help="simplify the robot's meshes into cubes of this side [m] (0.01 for software rendering)")
    c.add_argument("--model", help="a model saved by `teleassist fit`")
    c.add_argument("--out", help="where the logs go (default: runs/<task>)")
    c.set_defaults(func=cmd_console)

    b = sub.add_parser("bench", help="run the benchmarks in benchmarks/ (prints their tables)")
    b.add_argument("--quick", action="store_true")
    b.add_argument("--only", help="comma-separated benchmark names (assist, lqt, qpid, sim, wholebody)")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (TeleassistError, ValueError, OSError) as err:
        if args.debug:
            raise
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        print(f"teleassist: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("teleassist: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug, not bad input: still one line, the traceback with --debug
        if args.debug:
            raise
        print(f"teleassist: internal error: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''} "
              "(rerun with --debug for the traceback and report it)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
