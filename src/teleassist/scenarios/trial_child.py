"""A trial's own process: a persistent child a Dask worker hands its trials to.

A trial run in a Dask worker's thread shares its process (its GIL, its caches) with the worker's
event loop: heartbeats, the periodic callbacks, the comms. Measured side by side with the same
trial in a fresh plain process (``benchmarks/trial_cpu.py``, session 13, 200 trials of 5 s), the
trial's thread CPU was +4.6 % [+1.6, +8.6] on a worker. So the engine's Dask task only *waits*: it
sends the call to a child process of the worker (started once, on the worker's first trial or at
the cluster's warm-up, then reused) and the trial runs there, in a process as plain as a fresh
interpreter: one thread computing, one thread blocked in ``read`` (below), nothing that wakes up.

The child is a plain interpreter (``python -m teleassist.scenarios.trial_child``, started with
:mod:`subprocess`: a Dask worker is a daemonic ``multiprocessing`` process, which may not have
``multiprocessing`` children), with the parent's ``sys.path``; its environment is the worker's
(``OMP_NUM_THREADS`` etc. included). Three pipes: calls in, results out, and a *lifeline* whose
write end only the parent holds: a thread of the child blocks reading it and ``os._exit`` s the
child when it reads end-of-file, i.e. when the parent is gone however it went (closed, killed by
the nanny, ``kill -9``): no orphan runs on. The parent also kills its children at exit.

A child that dies in a call (killed, out of memory, a crash in native code) raises
:class:`ChildDied` in the caller; the next call starts a new child. The engine's
:func:`~teleassist.scenarios.evaluation.execute_in_child` retries the trial then (as Dask retries a
trial whose worker died), so a killed child costs a rerun, never a record.
"""

from __future__ import annotations

import atexit
import os
import pickle
import subprocess
import sys
import threading
import traceback
from multiprocessing.connection import Connection
from typing import Any, Callable

__all__ = ["ChildDied", "call", "child_pids", "stats"]


class ChildDied(RuntimeError):
    """The child process running a call ended before it answered."""


class ChildError(RuntimeError):
    """The call raised in the child (its traceback is the message)."""


def _dumps(obj: Any) -> bytes:
    try:  # functions defined in a script (shipped by value by Dask) pickle only with cloudpickle
        import cloudpickle

        return cloudpickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    except ImportError:  # pragma: no cover
        return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


class _Child:
    """One child process and its pipes (the parent's side)."""

    def __init__(self) -> None:
        req_r, req_w = os.pipe()  # calls: parent -> child
        res_r, res_w = os.pipe()  # results: child -> parent
        life_r, life_w = os.pipe()  # lifeline: nothing is written; EOF in the child = the parent is gone
        fds = (req_r, res_w, life_r)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "teleassist.scenarios.trial_child", *map(str, fds)],
                pass_fds=fds,
                stdin=subprocess.DEVNULL,
                close_fds=True,
            )
        finally:
            for fd in fds:
                os.close(fd)
        self.calls = Connection(req_w, readable=False)
        self.results = Connection(res_r, writable=False)
        self.lifeline = life_w
        self.calls.send_bytes(_dumps(list(sys.path)))  # the parent's import path, as multiprocessing's spawn does

    @property
    def pid(self) -> int:
        return self.proc.pid

    def call(self, fn: Callable, *args: Any) -> Any:
        try:
            self.calls.send_bytes(_dumps((fn, args)))
            ok, value = pickle.loads(self.results.recv_bytes())
        except (EOFError, OSError) as e:
            code = self.close(kill=True)
            raise ChildDied(f"the trial's child process (pid {self.pid}) ended during the call (exit code {code})") from e
        if not ok:
            raise ChildError(value)
        return value

    def close(self, kill: bool = False) -> int | None:
        for c in (self.calls, self.results):
            try:
                c.close()
            except OSError:  # pragma: no cover
                pass
        if self.lifeline is not None:
            os.close(self.lifeline)  # the child exits on its own (EOF on the lifeline)
            self.lifeline = None
        if kill and self.proc.poll() is None:
            self.proc.kill()
        try:
            return self.proc.wait(10)
        except subprocess.TimeoutExpired:  # pragma: no cover
            self.proc.kill()
            return self.proc.wait()


_IDLE: list[_Child] = []  # children not running a call now (one per thread that has called)
_ALL: set[_Child] = set()
_LOCK = threading.Lock()
_STATS = {"started": 0, "died": 0}


def _take() -> _Child:
    with _LOCK:
        if _IDLE:
            return _IDLE.pop()
        if not _ALL:
            atexit.register(_close_all)
        child = _Child()
        _ALL.add(child)
        _STATS["started"] += 1
        return child


def call(fn: Callable, *args: Any) -> Any:
    """``fn(*args)`` in a child process of this one (a persistent one, reused; started if none is idle).

    Raises :class:`ChildDied` if the child ended during the call (the next call starts a new one)
    and :class:`ChildError` if ``fn`` raised there.
    """
    child = _take()
    try:
        value = child.call(fn, *args)
    except ChildDied:
        with _LOCK:
            _ALL.discard(child)
            _STATS["died"] += 1
        raise
    except BaseException:  # ChildError: the child is fine; anything else (KeyboardInterrupt): not reusable
        if not isinstance(sys.exc_info()[1], ChildError):
            with _LOCK:
                _ALL.discard(child)
            child.close(kill=True)
            raise
        with _LOCK:
            _IDLE.append(child)
        raise
    with _LOCK:
        _IDLE.append(child)
    return value


def child_pids() -> list[int]:
    """The pids of this process's trial children (alive or not yet reaped)."""
    with _LOCK:
        return sorted(c.pid for c in _ALL)


def stats() -> dict:
    """``{"started": children started, "died": children that ended during a call, "pids": [...]}``."""
    with _LOCK:
        return dict(_STATS, pids=sorted(c.pid for c in _ALL))


def _close_all() -> None:
    with _LOCK:
        children = list(_ALL)
        _ALL.clear()
        _IDLE.clear()
    for c in children:
        c.close(kill=True)


# -- the child's side ---------------------------------------------------------------------------------


def _watch_lifeline(fd: int) -> None:
    """Block reading the lifeline; at end-of-file (the parent is gone) end this process at once."""
    while True:
        try:
            if not os.read(fd, 1):
                break
        except InterruptedError:  # pragma: no cover
            continue
        except OSError:  # pragma: no cover
            break
    os._exit(70)


def _serve(req_fd: int, res_fd: int, life_fd: int) -> None:
    import signal

    # a Ctrl-C in the terminal reaches the whole process group: the parent (the worker, the client)
    # decides what happens to a running trial, and this process ends with it (the lifeline)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_lifeline, args=(life_fd,), daemon=True, name="lifeline").start()
    calls = Connection(req_fd, writable=False)
    results = Connection(res_fd, readable=False)
    sys.path[:] = pickle.loads(calls.recv_bytes())
    while True:
        try:
            data = calls.recv_bytes()
        except EOFError:
            return
        try:
            fn, args = pickle.loads(data)
            out = (True, fn(*args))
        except Exception:
            out = (False, traceback.format_exc())
        results.send_bytes(pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL))


if __name__ == "__main__":
    _serve(*map(int, sys.argv[1:4]))
