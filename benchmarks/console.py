"""The console's loop seen from a WebSocket client: a message's arrival -> the first torque using it.

Starts ``teleassist console``'s session and server in this process (valve_turn, shared mode, real
time), connects one client (Python ``websockets``, no browser: what the loop adds, without a page's
rendering), holds the clutch and changes the rate direction ``--changes`` times at 10 Hz, each
message stamped with the wall clock. The loop acknowledges each change with the wall time of the
first torque computed with it. Printed: median / p90 / max of send -> torque and of arrival ->
torque [ms], the loop's real-time factor and the load average (the machine is shared).
The browser's share (key press -> page sends) is measured by ``tests/test_console_browser.py``.

    python3 benchmarks/console.py [--changes 40] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--changes", type=int, default=40)
    p.add_argument("--quick", action="store_true", help="10 changes")
    args = p.parse_args()
    n = 10 if args.quick else args.changes

    from websockets.sync.client import connect

    from teleassist.console.server import ConsoleServer
    from teleassist.console.session import ConsoleSession

    session = ConsoleSession("valve_turn", mode="shared", seed=0, duration=60.0, save=False)
    server = ConsoleServer(session, port=0)
    url = server.start()
    acks, t_sim = [], []
    try:
        with connect(url.replace("http://", "ws://") + "ws", max_size=None) as ws:
            ws.recv()  # hello

            def drain(until: float) -> None:
                while time.monotonic() < until:
                    try:
                        m = ws.recv(timeout=max(0.0, until - time.monotonic()))
                    except TimeoutError:
                        return
                    if isinstance(m, str):
                        m = json.loads(m)
                        if m["type"] == "frame":
                            acks.extend(m["acks"])
                            t_sim.append((time.monotonic(), m["readout"]["t"]))

            drain(time.monotonic() + 3.0)  # first ticks compile and plan
            for k in range(n + 1):
                axes = [0.0, 0.0, 0.0] if k % 2 else [0.0, 0.0, 0.5]
                ws.send(json.dumps({"type": "input", "seq": k, "stamp": time.time() * 1e3, "clutch": True, "axes": axes}))
                drain(time.monotonic() + 0.1)
            drain(time.monotonic() + 1.0)
    finally:
        server.stop()
    send = np.array([a[1] for a in acks if a[1] is not None])
    arrival = np.array([a[2] for a in acks])
    (w0, s0), (w1, s1) = t_sim[len(t_sim) // 4], t_sim[-1]
    print(f"| client message -> first torque | median {np.median(send):.1f} ms | p90 {np.percentile(send, 90):.1f} ms | max {send.max():.1f} ms | n = {send.size} |")
    print(f"| arrival in the loop's server -> first torque | median {np.median(arrival):.1f} ms | p90 {np.percentile(arrival, 90):.1f} ms | max {arrival.max():.1f} ms | |")
    print(f"real-time factor {(s1 - s0) / (w1 - w0):.2f}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
