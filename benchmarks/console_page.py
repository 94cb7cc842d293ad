"""The console in headless Chromium: key press -> first torque using it, and the page's frame rate.

Starts ``teleassist console``'s session and server in this process (valve_turn, shared mode, real
time), opens the page in Debian's chromium (headless, software WebGL: SwiftShader) through
playwright, lets it run ``--seconds`` and then, in teleop with the clutch held, taps D ``--taps``
times (60 ms down, 60 ms up: each press and release is one change of the command). Printed, per
run: key press -> first torque (median, p90, max) [ms] and its part from the message's arrival in
the server; the page's handler delay (key event created -> handled, the main thread's backlog);
scene renders, animation frames and states received per second; the robot's triangle count; the
loop's real-time factor; the load average before and after (the machine is shared).
``--busy`` also runs a process that spins on the machine's cores for the whole run (the second
core busy). ``--query quality=high`` forces the full-resolution view.

    python3 benchmarks/console_page.py [--seconds 5] [--taps 20] [--busy] [--lite-cell 0.05]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np

ARGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


def _spin(stop) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100000):
            x += 1


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--taps", type=int, default=20)
    p.add_argument("--busy", action="store_true", help="a process spinning on the other core")
    p.add_argument("--lite-cell", type=float, default=0.05, help="ConsoleServer's lite_cell [m]")
    p.add_argument("--query", default="", help="page query, e.g. quality=high")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args = p.parse_args()

    from playwright.sync_api import sync_playwright

    from teleassist.console.server import ConsoleServer
    from teleassist.console.session import ConsoleSession

    load0 = os.getloadavg()[0]
    stop = mp.Event()
    spinner = mp.Process(target=_spin, args=(stop,), daemon=True) if args.busy else None
    if spinner is not None:
        spinner.start()
    session = ConsoleSession("valve_turn", mode="shared", seed=0, duration=120.0, save=False)
    server = ConsoleServer(session, port=0, lite_cell=args.lite_cell)
    url = server.start()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            page.goto(url + (f"?{args.query}" if args.query else ""))
            page.wait_for_function("window.consoleStats && consoleStats.sceneReady && consoleStats.frames > 5", timeout=120000)
            page.evaluate("""() => {
                window.bench = { handler: [], raf: 0 };
                window.addEventListener('keydown', ev => bench.handler.push(performance.now() - ev.timeStamp), true);
                window.addEventListener('keyup', ev => bench.handler.push(performance.now() - ev.timeStamp), true);
                (function f() { bench.raf++; requestAnimationFrame(f); })();
            }""")
            page.wait_for_timeout(1000)
            t0, s0 = time.monotonic(), page.evaluate("consoleStats.readout.t")
            r0, n0, raf0 = page.evaluate("[consoleStats.renders, consoleStats.received, bench.raf]")
            page.wait_for_timeout(1000 * args.seconds)
            wall = time.monotonic() - t0
            r1, n1, raf1 = page.evaluate("[consoleStats.renders, consoleStats.received, bench.raf]")
            rt = (page.evaluate("consoleStats.readout.t") - s0) / wall
            triangles = page.evaluate("viewer.renderer.info.render.triangles")
            page.keyboard.press("Digit1")
            page.keyboard.down("Space")
            page.wait_for_timeout(300)
            for _ in range(args.taps):
                page.keyboard.down("KeyD")
                page.wait_for_timeout(60)
                page.keyboard.up("KeyD")
                page.wait_for_timeout(60)
            page.keyboard.up("Space")
            page.wait_for_timeout(1000)
            acks = [a for a in page.evaluate("consoleStats.acks") if a[1] is not None]
            handler = np.array(page.evaluate("bench.handler"))
            quality = page.evaluate("consoleStats.quality")
            browser.close()
    finally:
        server.stop()
        if spinner is not None:
            stop.set()
            spinner.join(5)
    lat, arrival = np.array([a[1] for a in acks]), np.array([a[2] for a in acks])
    print(f"load average {load0:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores{', second core busy' if args.busy else ''}; "
          f"page quality {quality}, {triangles} triangles")
    print(f"| key press -> first torque | median {np.median(lat):.1f} ms | p90 {np.percentile(lat, 90):.1f} ms | max {lat.max():.1f} ms | n = {lat.size} |")
    print(f"| of which arrival in the server -> torque | median {np.median(arrival):.1f} ms | p90 {np.percentile(arrival, 90):.1f} ms | max {arrival.max():.1f} ms | |")
    print(f"| key event -> page handler | median {np.median(handler):.1f} ms | p90 {np.percentile(handler, 90):.1f} ms | max {handler.max():.1f} ms | |")
    print(f"page: {(r1 - r0) / wall:.1f} scene renders/s, {(raf1 - raf0) / wall:.1f} animation frames/s, {(n1 - n0) / wall:.1f} states received/s; "
          f"loop {rt:.2f}x real time")


if __name__ == "__main__":
    main()
