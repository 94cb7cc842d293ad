"""The console in headless Chromium: key press -> first torque using it, and the page's frame rate.

Starts ``teleassist console``'s session and server in this process (valve_turn, shared mode, real
time), opens the page in Debian's chromium (headless, software WebGL: SwiftShader) through
playwright and makes ``--repeat`` runs in the one page session. A run: the frame rate over
``--seconds``, then in teleop with the clutch held ``--taps`` taps of D (A on even runs; 60 ms down,
60 ms up: each press and release is one change of the command), then back to shared mode.
Printed per run, and as medians over the runs: key press -> first torque (median, p90) [ms] and its
parts: key event created -> the page's handler (the main thread's backlog: a software-rendered
frame holds it while SwiftShader draws, the canvas being read back for the software compositor),
the page's send -> the server's handler (Chromium's network process, the socket, the server
thread's wake-up and the GIL), arrival in the server -> torque (waiting for the loop's tick); scene
renders, animation frames and states received per second; the loop's real-time factor; the load
average before and after each run (the machine is shared: compare against a baseline measured
in the same session, e.g. the previous commit's source with another PYTHONPATH).
``--busy`` also runs a process that spins on the machine's cores for the whole run (the second
core busy). ``--query quality=high`` forces the full view, ``--query scale=0.4`` fixes the pixel ratio
(session 9's page; by default a software page adapts it: the ratio at each run's end is printed).

    python3 benchmarks/console_page.py [--repeat 5] [--seconds 5] [--taps 20] [--busy] [--lite-cell 0.05] [--lite-triangles 6000]
"""

from __future__ import annotations

import argparse
import json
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
    p.add_argument("--repeat", type=int, default=5, help="runs (frame rate, then taps) in one page session; medians over them")
    p.add_argument("--busy", action="store_true", help="a process spinning on the other core")
    p.add_argument("--lite-cell", type=float, default=0.05, help="ConsoleServer's lite_cell [m]")
    p.add_argument("--lite-triangles", type=int, default=6000, help="ConsoleServer's lite_triangles (0: lite_cell's clustering)")
    p.add_argument("--query", default="", help="page query, e.g. quality=high")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args = p.parse_args()

    from playwright.sync_api import sync_playwright

    from teleassist.console.server import ConsoleServer
    from teleassist.console.session import ConsoleSession

    stop = mp.Event()
    spinner = mp.Process(target=_spin, args=(stop,), daemon=True) if args.busy else None
    if spinner is not None:
        spinner.start()
    session = ConsoleSession("valve_turn", mode="shared", seed=0, duration=600.0, save=False)
    server = ConsoleServer(session, port=0, lite_cell=args.lite_cell, lite_triangles=args.lite_triangles)
    received: dict[int, float] = {}  # seq -> wall clock [ms since the epoch] at the server's handler
    on_message = server._on_message

    def timed(client, message):
        if isinstance(message, str) and '"seq"' in message:
            received.setdefault(json.loads(message).get("seq"), time.time() * 1e3)
        on_message(client, message)

    server._on_message = timed
    published = [0]  # snapshots the loop published (what the page could get)
    publish = session._publish

    def counted(*a, **k):
        published[0] += 1
        publish(*a, **k)

    session._publish = counted
    url = server.start()
    runs = []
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
                bench.sent = {};
                var send0 = window.send;  // the page's own send(): the wall clock at which each message leaves
                window.send = function (msg) { if (msg.seq !== undefined) { bench.sent[msg.seq] = Date.now(); } send0(msg); };
            }""")
            page.wait_for_timeout(1000)
            quality = page.evaluate("consoleStats.quality")
            triangles = page.evaluate("viewer.renderer.info.render.triangles")
            adaptive = page.evaluate("!!consoleStats.adaptiveScale")
            for k in range(args.repeat):
                runs.append(_window(page, args, received, published, key="KeyD" if k % 2 == 0 else "KeyA"))
                r = runs[-1]
                print(f"run {k + 1}: load {r['load'][0]:.2f} -> {r['load'][1]:.2f}; key -> torque median {r['latency']:.1f} ms (p90 {r['latency_p90']:.1f}, "
                      f"key event -> handler {r['handler']:.1f}, page sends -> server's handler {r['transit']:.1f}, arrival -> torque {r['arrival']:.1f}); {r['renders']:.1f} renders/s, "
                      f"{r['raf']:.1f} animation frames/s, {r['received']:.1f} states/s (of {r['published']:.1f} published); loop {r['rt']:.2f}x; pixel ratio {r['scale']:.2f} ({r['scale_changes']} changes)", flush=True)
            browser.close()
    finally:
        server.stop()
        if spinner is not None:
            stop.set()
            spinner.join(5)
    med = {key: float(np.median([r[key] for r in runs])) for key in runs[0] if key != "load"}
    print(f"{len(runs)} runs, load average {runs[0]['load'][0]:.2f} -> {runs[-1]['load'][1]:.2f} on {os.cpu_count()} cores"
          f"{', second core busy' if args.busy else ''}; page quality {quality}, {triangles} triangles; medians over the runs:")
    print(f"| key press -> first torque | median {med['latency']:.1f} ms | p90 {med['latency_p90']:.1f} ms |")
    print(f"| of which key event -> page handler | median {med['handler']:.1f} ms | |")
    print(f"| page sends -> the server's handler has it | median {med['transit']:.1f} ms | |")
    print(f"| arrival in the server -> torque | median {med['arrival']:.1f} ms | |")
    print(f"page: {med['renders']:.1f} scene renders/s, {med['raf']:.1f} animation frames/s, {med['received']:.1f} states received/s (the loop published {med['published']:.1f}/s); loop {med['rt']:.2f}x real time; pixel ratio {med['scale']:.2f}{' (adaptive)' if adaptive else ''}")


def _window(page, args, received: dict, published: list, key: str) -> dict:
    """One run: the frame rate over ``args.seconds``, then ``args.taps`` taps of ``key`` in teleop
    with the clutch held; back to shared mode at the end."""
    load0 = os.getloadavg()[0]
    n_acks0, changes0 = page.evaluate("[consoleStats.acks.length, consoleStats.scaleChanges || 0]")
    page.evaluate("bench.handler = []")
    t0, s0 = time.monotonic(), page.evaluate("consoleStats.readout.t")
    r0, n0, raf0 = page.evaluate("[consoleStats.renders, consoleStats.received, bench.raf]")
    p0 = published[0]
    page.wait_for_timeout(1000 * args.seconds)
    wall = time.monotonic() - t0
    p1 = published[0]
    r1, n1, raf1 = page.evaluate("[consoleStats.renders, consoleStats.received, bench.raf]")
    rt = (page.evaluate("consoleStats.readout.t") - s0) / wall
    page.keyboard.press("Digit1")
    page.keyboard.down("Space")
    page.wait_for_timeout(300)
    for _ in range(args.taps):
        page.keyboard.down(key)
        page.wait_for_timeout(60)
        page.keyboard.up(key)
        page.wait_for_timeout(60)
    page.keyboard.up("Space")
    page.wait_for_timeout(1000)
    page.keyboard.press("Digit2")
    acks = [a for a in page.evaluate(f"consoleStats.acks.slice({n_acks0})") if a[1] is not None]
    handler = np.array(page.evaluate("bench.handler"))
    lat, arrival = np.array([a[1] for a in acks]), np.array([a[2] for a in acks])
    sent = page.evaluate("bench.sent")
    transit = np.array([received[a[0]] - sent[str(a[0])] for a in acks if a[0] in received and str(a[0]) in sent])
    return {"load": (load0, os.getloadavg()[0]), "latency": float(np.median(lat)), "latency_p90": float(np.percentile(lat, 90)),
            "arrival": float(np.median(arrival)), "handler": float(np.median(handler)), "transit": float(np.median(transit)),
            "renders": (r1 - r0) / wall, "published": (p1 - p0) / wall, "raf": (raf1 - raf0) / wall, "received": (n1 - n0) / wall, "rt": rt,
            "scale": page.evaluate("consoleStats.pixelScale"), "scale_changes": page.evaluate("consoleStats.scaleChanges") - changes0}


if __name__ == "__main__":
    main()
