"""Benchmark helpers: keep the second core busy (a spinning child process), and the load line."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os


def _spin() -> None:
    x = 0
    while True:
        x += 1


@contextlib.contextmanager
def busy_core(enabled: bool = True):
    """While inside: one child process spins on a core (ended, by its own handle, on exit)."""
    if not enabled:
        yield None
        return
    p = mp.get_context("spawn").Process(target=_spin, daemon=True)
    p.start()
    try:
        yield p
    finally:
        p.terminate()
        p.join(2.0)


def load_line(label: str) -> str:
    la = os.getloadavg()
    return f"{label}: os.getloadavg() = ({la[0]:.2f}, {la[1]:.2f}, {la[2]:.2f}) on {os.cpu_count()} cores"
