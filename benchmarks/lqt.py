"""Timing of the multi-frame LQT solvers: recursive vs batch vs a naive dense reference.

Run: ``python3 benchmarks/lqt.py`` (full grid T in {50, 100, 200, 400}, D in {2, 6}, P in {1, 2, 3})
or ``python3 benchmarks/lqt.py --quick`` (a few sizes, fewer repetitions). Prints markdown tables.

- *recursive*: ``solve_lqt(..., method="recursive")`` from raw per-frame arrays, including input
  checks (symmetry/PSD of every ``Q_t^(j)``), frame fusion, backward Riccati, and the forward pass
  with per-step ``Sigma_u``, ``Sigma_zeta``; with the numba backend when installed, and again with
  the pure numpy backend (*recursive (numpy)*).
- *batch*: ``solve_lqt(..., method="batch")`` (lifted Cholesky, per-step marginals and all gains).
- *dense*: the paper's formula written the naive way (as pbdlib's scripts): dense block-diagonal
  ``Q_s^(j)`` of size ``(T d)^2`` per frame, ``Sigma_u = inv(sum_j S_u^T Q^(j) S_u + R_s)`` by an
  explicit inverse, ``Sigma_zeta = S_u Sigma_u S_u^T`` in full, first gain
  ``Sigma_u S_u^T Q S_zeta``.
- *MPC replan*: :class:`teleassist.control.MPC` with whole-task targets set once (checked and fused
  once), replanning at a new task index each time (new window: full backward + forward pass), and
  from a new state in an unchanged window (backward pass reused).
- *bimanual 6-D replan* (issue 14): :class:`teleassist.control.PoseLQT` for two hands with position and
  orientation (D = 12, coupled), T = 100, P = 2, re-linearised around the previous plan at every replan
  (log maps and transports of the targets, checks, fusion, backward and forward passes with per-step
  covariances, planned orientations); beside it, in the same run, the 3-D baseline (D = 6) solved the
  same way from per-frame targets (``solve_lqt``: checks, fusion, both passes).

``--pose-only`` runs only that comparison: ``--rounds`` rounds, each timing the 3-D baseline and the 6-D
replan interleaved (median wall time per round and thread CPU time), the reported figure the median over
the rounds; once with the second core idle (as far as this benchmark is concerned: other users of a
shared machine are not under its control, hence the load average printed) and once with it busy, the
benchmark keeping it busy itself (a spinning child process pinned to the other CPU, this process pinned to
its own; ``--busy no`` skips it).

BLAS runs on one thread by default (``--blas-threads``; set before numpy loads and again with
threadpoolctl).

Measured 2026-12-16 (session 7, ``nice -n 10 python3 benchmarks/lqt.py --pose-only --rounds 7``, twice, load
average 8.9-9.3 on 2 CPUs from other users): 6-D replan 1.50 / 1.76 ms thread CPU, median wall 1.71 / 5.01 ms
(second core idle) and 5.56 / 5.70 ms (busy); 3-D baseline 0.61-0.87 ms wall; 6-D with targets checked
once 1.18-1.40 ms CPU, 1.34-2.21 ms wall (idle), 1.56-1.95 ms (busy). The 6-D replan's wall time is its CPU
time plus waits behind other processes (per-round medians 1.5-11.5 ms in the same run; the 0.6 ms 3-D
solve mostly fits between them): <= 3 ms in CPU time, in wall time only on a quiet core. Each entry is the median wall time over repetitions in the same run (the machine is shared, so
medians); ratios are against the recursive solver measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _blas_threads_from_argv(argv: list[str]) -> str:
    """``--blas-threads N`` must act before numpy loads OpenBLAS; 0 keeps the library default."""
    value = "1"
    for i, arg in enumerate(argv):
        if arg == "--blas-threads" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith("--blas-threads="):
            value = arg.split("=", 1)[1]
    if value != "0":
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = value
    return value


BLAS_THREADS = _blas_threads_from_argv(sys.argv[1:]) if __name__ == "__main__" else "0"

import numpy as np  # noqa: E402

from teleassist.control import MPC, double_integrator, lifted, solve_lqt  # noqa: E402
from teleassist.control.lqt import HAVE_NUMBA  # noqa: E402


def make_problem(D: int, P: int, T: int, seed: int = 0, dt: float = 0.01, r: float = 1e-3):
    """Random well-conditioned targets: SPD precisions with eigenvalues in [1, 100]."""
    rng = np.random.default_rng(seed)
    d = 2 * D
    mu = np.cumsum(rng.normal(scale=0.01, size=(P, T, d)), axis=1)
    V = np.linalg.qr(rng.normal(size=(P, T, d, d)))[0]
    Q = V @ (rng.uniform(1.0, 100.0, size=(P, T, d))[..., None] * np.swapaxes(V, -1, -2))
    Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
    A, B = double_integrator(D, dt)
    return mu, Q, r * np.eye(D), rng.normal(size=d), A, B


def dense_reference(mu, Q, R, zeta1, S_zeta, S_u):
    """The naive lifted solution: dense Q_s^(j), explicit inverse, full Sigma_zeta.

    ``S_zeta``, ``S_u`` are built once outside the timing (pbdlib keeps them per horizon).
    """
    P, T, d = mu.shape
    D = R.shape[0]
    Rs = np.kron(np.eye(T - 1), R)
    Hm = Rs.copy()
    g = np.zeros((T - 1) * D)
    G = np.zeros(((T - 1) * D, d))
    for j in range(P):
        Qj = np.zeros((T * d, T * d))
        for t in range(T):
            Qj[t * d:(t + 1) * d, t * d:(t + 1) * d] = Q[j, t]
        SuQ = S_u.T @ Qj
        Hm += SuQ @ S_u
        g += SuQ @ (mu[j].ravel() - S_zeta @ zeta1)
        G += SuQ @ S_zeta
    Sigma_u = np.linalg.inv(Hm)
    u = Sigma_u @ g
    Sigma_zeta = S_u @ Sigma_u @ S_u.T
    K1 = (Sigma_u @ G)[:D]
    return u, Sigma_u, Sigma_zeta, K1


def make_pose_problem(n_hands: int, P: int, T: int, seed: int = 0):
    """Random pose targets on (R^3 x S^3)^H x R^{6H}: positions and orientations drifting over the horizon,
    SPD tangent-space precisions with eigenvalues in [1, 100]."""
    from teleassist.manifold import quat_exp, quat_multiply

    rng = np.random.default_rng(seed)
    H = n_hands
    n = 12 * H
    mu = np.zeros((P, T, 13 * H))
    for h in range(H):
        mu[..., 7 * h : 7 * h + 3] = np.cumsum(rng.normal(scale=0.01, size=(P, T, 3)), axis=1)
        w = np.cumsum(rng.normal(scale=0.02, size=(P, T, 3)), axis=1) + rng.normal(size=(P, 1, 3))
        mu[..., 7 * h + 3 : 7 * h + 7] = quat_exp(w)
    mu[..., 7 * H :] = rng.normal(scale=0.05, size=(P, T, 6 * H))
    V = np.linalg.qr(rng.normal(size=(P, T, n, n)))[0]
    Q = V @ (rng.uniform(1.0, 100.0, size=(P, T, n))[..., None] * np.swapaxes(V, -1, -2))
    Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
    pose0 = np.concatenate([np.r_[rng.normal(scale=0.05, size=3), quat_exp(rng.normal(size=3))] for _ in range(H)])
    return mu, Q, pose0, rng.normal(scale=0.1, size=6 * H)


def pose_replan_time(budget_s: float, T: int = 100, P: int = 2, check_inputs: bool = True) -> float:
    """Median time [s] of a bimanual 6-D replan: PoseLQT around the previous plan (one pass)."""
    from teleassist.control import PoseLQT

    mu, Q, pose0, twist0 = make_pose_problem(2, P, T, seed=5)
    lqt = PoseLQT(2, 0.01, T)
    plan = lqt.solve(mu, Q, 1e-3, pose0, twist0, n_iter=2)  # compile / warm up, first linearisation
    ref = plan.orientations

    def replan():
        lqt.solve(mu, Q, 1e-3, pose0, twist0, reference=ref, check_inputs=check_inputs)

    return median_time(replan, budget_s, 50, 2000), cpu_time(replan)


def _spin(stop) -> None:  # the busy second core: a pure-Python loop until told to stop
    x = 0
    while not stop.is_set():
        for _ in range(10000):
            x += 1


class BusyCore:
    """Context manager: a child process spinning on another CPU than this process's, both pinned
    (``os.sched_setaffinity``, Linux); a no-op on a single CPU."""

    def __enter__(self):
        import multiprocessing as mp

        self.proc = None
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if len(cpus) < 2:
            return self
        self.saved = set(cpus)
        mine, other = cpus[0], cpus[1]
        ctx = mp.get_context("fork")
        self.stop = ctx.Event()
        self.proc = ctx.Process(target=_spin, args=(self.stop,), daemon=True)
        self.proc.start()
        os.sched_setaffinity(self.proc.pid, {other})
        os.sched_setaffinity(0, {mine})
        time.sleep(0.2)
        return self

    def __exit__(self, *exc):
        if self.proc is not None:
            self.stop.set()
            self.proc.join(2.0)
            if self.proc.is_alive():
                self.proc.terminate()
            os.sched_setaffinity(0, self.saved)
        return False


def pose_rounds(rounds: int, reps: int = 100) -> dict:
    """``rounds`` rounds of ``reps`` interleaved calls of the 3-D baseline (``solve_lqt``, D = 6, checks
    included), the 6-D replan (``PoseLQT`` around the previous plan, checks included) and the 6-D replan
    with targets checked once; per round the median wall time and the median thread CPU time [s]; returns
    per problem the medians over the rounds and the per-round medians."""
    from teleassist.control import PoseLQT

    mu, Q, pose0, twist0 = make_pose_problem(2, 2, 100, seed=5)
    lqt = PoseLQT(2, 0.01, 100)
    ref = lqt.solve(mu, Q, 1e-3, pose0, twist0, n_iter=2).orientations  # compile / warm up
    mu3, Q3, R3, z3, A3, B3 = make_problem(6, 2, 100, seed=11)
    fns = {
        "3-D": lambda: solve_lqt(mu3, Q3, R3, z3, A3, B3),
        "6-D": lambda: lqt.solve(mu, Q, 1e-3, pose0, twist0, reference=ref),
        "6-D checked once": lambda: lqt.solve(mu, Q, 1e-3, pose0, twist0, reference=ref, check_inputs=False),
    }
    for f in fns.values():
        f()
    per = {k: ([], []) for k in fns}
    for _ in range(rounds):
        wall = {k: [] for k in fns}
        cpu = {k: [] for k in fns}
        for _ in range(reps):
            for k, f in fns.items():
                t0, c0 = time.perf_counter(), time.thread_time()
                f()
                cpu[k].append(time.thread_time() - c0)
                wall[k].append(time.perf_counter() - t0)
        for k in fns:
            per[k][0].append(float(np.median(wall[k])))
            per[k][1].append(float(np.median(cpu[k])))
    return {k: dict(wall=float(np.median(w)), cpu=float(np.median(c)), rounds=w) for k, (w, c) in per.items()}


def pose_only(rounds: int, busy: bool) -> int:
    print("## Bimanual replan, T = 100, P = 2: median over rounds of the per-round median [ms]\n")
    print("| second core | problem | wall | thread CPU | wall, per round | load average |")
    print("|---|---|---:|---:|---|---:|")
    verdicts = []
    for label in (["idle", "busy (this benchmark)"] if busy else ["idle"]):
        cm = BusyCore() if label.startswith("busy") else None
        if cm is not None:
            cm.__enter__()
        try:
            res = pose_rounds(rounds)
        finally:
            if cm is not None:
                cm.__exit__(None, None, None)
        load = os.getloadavg()[0]
        for k, r in res.items():
            print(f"| {label} | {k} | {fmt_ms(r['wall'])} | {fmt_ms(r['cpu'])} | "
                  f"{' '.join(fmt_ms(w) for w in r['rounds'])} | {load:.1f} |", flush=True)
        verdicts.append((label, res["6-D"]["wall"], res["3-D"]["wall"], load))
    print("\n## Target: bimanual 6-D replan (D = 12, checks included) <= 3 ms, median wall time\n")
    for label, six, three, load in verdicts:
        print(f"- second core {label}: {fmt_ms(six)} ms ({'met' if six <= 3e-3 else 'NOT met'}); 3-D baseline "
              f"{fmt_ms(three)} ms; load average {load:.1f} on {os.cpu_count()} CPUs")
    return 0


def cpu_time(fn, reps: int = 100) -> float:
    """Mean process CPU time [s] of ``fn()`` (on a shared, loaded machine the wall time also counts the
    time other processes hold the cores; this does not)."""
    fn()
    t0 = time.process_time()
    for _ in range(reps):
        fn()
    return (time.process_time() - t0) / reps


def median_time(fn, budget_s: float, min_reps: int, max_reps: int) -> float:
    """Median wall time [s] of ``fn()``; the number of repetitions fits ``budget_s``."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    reps = int(np.clip(budget_s / max(first, 1e-9), min_reps, max_reps))
    times = [first] if reps == 1 else []
    for _ in range(reps if reps > 1 else 0):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def fmt_ms(t: float) -> str:
    return f"{t * 1e3:.3f}" if t < 0.01 else f"{t * 1e3:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few sizes and fewer repetitions")
    ap.add_argument("--blas-threads", default="1",
                    help="BLAS threads (default 1: the machine is shared and threaded OpenBLAS on mid-size "
                         "matrices then thrashes; 0 keeps the library default)")
    ap.add_argument("--pose-only", action="store_true",
                    help="only the bimanual 6-D vs 3-D replan, in rounds, second core idle and busy")
    ap.add_argument("--rounds", type=int, default=7, help="rounds of --pose-only (each 100 calls per problem)")
    ap.add_argument("--busy", choices=("yes", "no"), default="yes",
                    help="--pose-only: also with the second core kept busy by this benchmark")
    args = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    if BLAS_THREADS != "0":
        threadpool_limits(limits=int(BLAS_THREADS))  # also if numpy was loaded before the variables were set
    if args.pose_only:
        threads = "library default" if BLAS_THREADS == "0" else BLAS_THREADS
        print(f"BLAS threads: {threads}; numpy {np.__version__}; numba {HAVE_NUMBA}; {os.cpu_count()} CPUs; "
              f"load average {os.getloadavg()[0]:.2f} at start\n")
        return pose_only(args.rounds, args.busy == "yes")
    if args.quick:
        grid = [(50, 2, 1), (200, 2, 1), (200, 2, 3), (100, 6, 2)]
        budget = dict(rec=0.3, bat=0.5, den=0.5)
    else:
        grid = [(T, D, P) for D in (2, 6) for T in (50, 100, 200, 400) for P in (1, 2, 3)]
        budget = dict(rec=1.0, bat=1.5, den=2.0)

    threads = "library default" if BLAS_THREADS == "0" else BLAS_THREADS
    print(f"BLAS threads: {threads}; numpy {np.__version__}; {os.cpu_count()} CPUs; "
          f"load average {os.getloadavg()[0]:.2f} at start\n")
    print("## Multi-frame LQT: median time [ms] (recursive includes input checks and per-step covariances)\n")
    fast = "numba" if HAVE_NUMBA else "numpy"
    print(f"recursive: backend {fast!r}; recursive (numpy): the pure numpy/scipy-BLAS backend\n")
    print("| T | D | P | recursive | recursive (numpy) | batch | dense (naive) | dense / recursive "
          "| dense / recursive (numpy) | batch / recursive |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    results = {}
    for T, D, P in grid:
        mu, Q, R, zeta1, A, B = problem = make_problem(D, P, T, seed=T + 10 * D + P)
        S_zeta, S_u = lifted(A, B, T)
        rec = median_time(lambda: solve_lqt(*problem, backend=fast), budget["rec"], 20, 2000)
        rec_np = median_time(lambda: solve_lqt(*problem, backend="numpy"), budget["rec"], 20, 2000)
        bat = median_time(lambda: solve_lqt(*problem, method="batch"), budget["bat"], 3, 200)
        den = median_time(lambda: dense_reference(mu, Q, R, zeta1, S_zeta, S_u), budget["den"], 1, 50)
        # Same answer (sanity, not timed).
        if T * D <= 600:
            u_ref = dense_reference(mu, Q, R, zeta1, S_zeta, S_u)[0]
            err = np.abs(solve_lqt(*problem).u.ravel() - u_ref).max() / np.abs(u_ref).max()
            if err > 1e-6:
                print(f"warning: recursive vs dense relative error {err:.2e} at T={T}, D={D}, P={P}", file=sys.stderr)
        del S_zeta, S_u
        results[(T, D, P)] = (rec, bat, den)
        print(f"| {T} | {D} | {P} | {fmt_ms(rec)} | {fmt_ms(rec_np)} | {fmt_ms(bat)} | {fmt_ms(den)} | {den / rec:.0f}x "
              f"| {den / rec_np:.0f}x | {bat / rec:.0f}x |", flush=True)

    # Bimanual replan: D = 6 (two 3-D hands), T = 100, P = 2, through the MPC object.
    D, T, P, N = 6, 100, 2, 400
    mu, Q, R, _, A, B = make_problem(D, P, N, seed=7)
    mpc = MPC(A, B, R, T)
    mpc.set_targets(mu, Q)
    mpc.plan(np.zeros(2 * D), 0)  # compile / warm up
    rng = np.random.default_rng(0)
    zeta = rng.normal(size=2 * D)
    indices = iter(np.tile(np.arange(N - T), 100))
    new_window = median_time(lambda: mpc.plan(zeta, int(next(indices))), budget["rec"], 50, 2000)
    mpc.plan(zeta, 0)
    same_window = median_time(lambda: mpc.plan(zeta + 1e-3, 0), budget["rec"], 50, 2000)
    print("\n## Bimanual MPC replan (D = 6, T = 100, P = 2): median time [ms]\n")
    print("| replan | time |")
    print("|---|---:|")
    print(f"| new window (backward + forward pass, per-step covariances) | {fmt_ms(new_window)} |")
    print(f"| same window, new state (backward pass reused) | {fmt_ms(same_window)} |")

    # Bimanual 6-D replan: two hands, position + orientation, T = 100, P = 2 (issue 14).
    six_d, six_d_cpu = pose_replan_time(budget["rec"])
    six_d_checked_once, six_d_once_cpu = pose_replan_time(budget["rec"], check_inputs=False)
    mu3, Q3, R3, z3, A3, B3 = make_problem(6, 2, 100, seed=11)
    solve_lqt(mu3, Q3, R3, z3, A3, B3)
    three_d = median_time(lambda: solve_lqt(mu3, Q3, R3, z3, A3, B3), budget["rec"], 50, 2000)
    three_d_cpu = cpu_time(lambda: solve_lqt(mu3, Q3, R3, z3, A3, B3))
    print("\n## Bimanual replan from per-frame targets, T = 100, P = 2: median wall time and mean CPU time [ms]\n")
    print("| problem | wall | CPU |")
    print("|---|---:|---:|")
    print(f"| 3-D baseline: positions of two hands (D = 6), solve_lqt | {fmt_ms(three_d)} | {fmt_ms(three_d_cpu)} |")
    print(f"| 6-D: position + orientation of two hands (D = 12, coupled), PoseLQT re-linearised | {fmt_ms(six_d)} | {fmt_ms(six_d_cpu)} |")
    print(f"| 6-D, targets checked once (as MPC.set_targets does for the 3-D replan above) | {fmt_ms(six_d_checked_once)} | {fmt_ms(six_d_once_cpu)} |")

    print("\n## Targets\n")
    for P in (1, 2, 3):
        if (200, 2, P) in results:
            rec, _, den = results[(200, 2, P)]
            ok = rec < 2e-3 and den / rec >= 100
            print(f"- recursive T=200, D=2, P={P}: {fmt_ms(rec)} ms (< 2 ms), {den / rec:.0f}x faster than dense (>= 100x): "
                  f"{'met' if ok else 'NOT met'}")
    print(f"- bimanual replan D=6, T=100, P=2: {fmt_ms(new_window)} ms (< 3 ms): {'met' if new_window < 3e-3 else 'NOT met'}")
    print(f"- bimanual 6-D replan (pos + orientation, D=12), T=100, P=2: {fmt_ms(six_d)} ms wall, {fmt_ms(six_d_cpu)} ms CPU "
          f"(<= 3 ms): {'met' if six_d <= 3e-3 else 'NOT met'} in wall time, {'met' if six_d_cpu <= 3e-3 else 'NOT met'} in CPU "
          f"time (3-D baseline in the same run: {fmt_ms(three_d)} ms wall, {fmt_ms(three_d_cpu)} ms CPU; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
