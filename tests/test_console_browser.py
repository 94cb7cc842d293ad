"""The console in a real browser: Debian's chromium, headless, driven over DevTools by playwright.

One page session, in order: the page loads with nothing from the network; a second page only
watches; garbage is counted and ignored; in teleop, keys move the target and the hand follows; in
shared mode with the clutch released the assistant turns the valve by itself; the mode switch; a new
seeded scene, whose predecessor's log is a ``teleassist run`` log; nothing is requested from outside
the console. Measured and printed (not asserted): key press -> first torque using it (16 key
changes in teleop), and the page's frame rate while the loop runs (FPS_WINDOW of wall time in shared
mode, counted in the page, before the synthetic drive of the pixel-ratio controller).
``TELEASSIST_CONSOLE_SCREENSHOT=<png>`` also saves a screenshot of the page there.
"""

from __future__ import annotations

import json
import os
import shutil
import time

import numpy as np
import pytest

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]


def _chromium() -> str:
    path = CHROMIUM if os.access(CHROMIUM, os.X_OK) else shutil.which("chromium")
    if not path:
        pytest.skip("Debian's chromium is not installed (/usr/bin/chromium; `apt-get install chromium`)")
    return path


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    chromium = _chromium()
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright; no browser download needed)")
    from teleassist.console.server import ConsoleServer
    from teleassist.console.session import ConsoleSession

    out = tmp_path_factory.mktemp("console")
    session = ConsoleSession("valve_turn", mode="shared", seed=0, out=out, duration=60.0)
    server = ConsoleServer(session, port=0)  # a software-rendering page asks for the lighter robot itself
    url = server.start()
    try:
        yield chromium, sync_api, session, server, url
    finally:
        server.stop()


def _readout(page) -> dict:
    return page.evaluate("window.consoleStats.readout")


def _wait_sim(page, predicate, sim_timeout: float, wall_timeout: float = 240.0) -> dict:
    """Poll the readout until ``predicate(readout)`` or ``sim_timeout`` [s] of simulated time pass."""
    t0 = _readout(page)["t"]
    deadline = time.monotonic() + wall_timeout
    while time.monotonic() < deadline:
        r = _readout(page)
        if predicate(r):
            return r
        if r["t"] - t0 > sim_timeout:
            break
        page.wait_for_timeout(50)
    raise AssertionError(f"not reached within {sim_timeout} s simulated: {r}")


FPS_WINDOW = 5.0  # [s] of wall time over which the page's frame rate is counted


def _page_rates(page, seconds: float) -> dict:
    """The page's rates over ``seconds`` [s] of wall time, counted in the page (one read at each
    end, so the counts and the interval agree): scene renders, states drawn, states received and
    animation frames per second [1/s], the loop's real-time factor over the window, the pixel
    ratio at its end and its changes during it."""
    read = """() => ({ renders: consoleStats.renders, drawn: consoleStats.frames, received: consoleStats.received,
                       raf: windowRaf, now: performance.now(), t: consoleStats.readout.t, scale: consoleStats.pixelScale,
                       changes: consoleStats.scaleChanges })"""
    page.evaluate("() => { if (window.windowRaf === undefined) { window.windowRaf = 0; (function f() { windowRaf++; requestAnimationFrame(f); })(); } }")
    a = page.evaluate(read)
    page.wait_for_timeout(1000 * seconds)
    b = page.evaluate(read)
    wall = (b["now"] - a["now"]) / 1000
    rates = {k: (b[k] - a[k]) / wall for k in ("renders", "drawn", "received", "raf")}
    return {**rates, "wall": wall, "loop": (b["t"] - a["t"]) / wall, "scale": b["scale"], "changes": b["changes"] - a["changes"]}


def test_the_console_page_drives_the_robot(console):
    chromium, sync_api, session, server, url = console
    load0 = os.getloadavg()[0]
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=ARGS)
        try:
            context = browser.new_context(viewport={"width": 1280, "height": 720})
            requests = []  # every request of the context's pages, the watcher's too, for the whole test
            context.on("request", lambda r: requests.append(r.url))
            page = context.new_page()
            page.goto(url)
            page.wait_for_function("window.consoleStats && consoleStats.sceneReady && consoleStats.frames > 5", timeout=120000)
            assert url in requests and url + "meshcat.js" in requests, requests
            assert page.evaluate("consoleStats.role") == "control"
            # software rendering (SwiftShader): the low view, lit per vertex (no Phong material left)
            assert page.evaluate("consoleStats.quality") == "low"
            materials = page.evaluate("(() => { var n = {}; viewer.scene.traverse(o => { if (o.isMesh) { n[o.material.type] = (n[o.material.type] || 0) + 1; } }); return n; })()")
            assert materials.get("MeshLambertMaterial", 0) > 50 and "MeshPhongMaterial" not in materials, materials
            assert page.evaluate("viewer.scene.background === null")  # cleared to one colour, no sky texture
            # ... meshcat's primitives with fewer facets (cylinders 16 segments around, spheres 12 x 8)
            facets = page.evaluate("(() => { var n = []; viewer.scene.traverse(o => { var p = o.isMesh && o.geometry.parameters; if (p) { n.push(p.radialSegments || p.widthSegments || 0); } }); return n; })()")
            assert facets and max(facets) <= 16, facets
            # states that arrive together are drawn one per animation frame, oldest first, at most
            # 2 waiting: three at once (the loop's own held back) -> the 2nd and 3rd, in two frames;
            # when the animation frames come late (LATE_FRAME [ms]; 0 here: always), only the newest
            burst = """late => new Promise(done => {
                var real = onFrameMessage, apply = applyFrame, late0 = LATE_FRAME, out = [], raf = 0;
                window.onFrameMessage = function (m) {
                    window.onFrameMessage = function () {};
                    window.applyFrame = function (x) { out.push([x.tag, raf]); apply(x); };
                    LATE_FRAME = late;
                    for (var k = 1; k <= 3; k++) { real(Object.assign({}, m, { tag: k })); }
                    (function f() { if (++raf < 6) { requestAnimationFrame(f); } else {
                        window.onFrameMessage = real; window.applyFrame = apply; LATE_FRAME = late0; done(out); } })();
                };
            })"""
            drawn = page.evaluate(burst, 1e9)
            assert [tag for tag, _ in drawn] == [2, 3] and drawn[0][1] < drawn[1][1], drawn
            assert [tag for tag, _ in page.evaluate(burst, 0)] == [3]
            # a second page watches: same frames, its control messages are refused
            watcher = context.new_page()
            watcher.set_viewport_size({"width": 640, "height": 360})
            watcher.goto(url)
            watcher.wait_for_function("window.consoleStats && consoleStats.role === 'watch' && consoleStats.frames > 2", timeout=60000)
            refused = session.rejected["not_controller"]
            watcher.keyboard.press("KeyN")
            watcher.keyboard.press("Digit3")
            page.wait_for_timeout(300)
            assert session.rejected["not_controller"] == refused + 2
            watcher.close()

            # garbage over the controlling socket: counted, ignored, the loop goes on
            garbage = ["garbage{", "[]", "x" * 5000, '{"type": "mode", "mode": "evil"}', '{"type": "input", "clutch": true, "axes": [NaN, 0, 0]}',
                       '{"type": "input", "clutch": true, "axes": [1e308, 0, 0]}', '{"type": "reset", "seed": -4}', "[" * 1500]
            before = sum(session.rejected.values())
            t_before = _readout(page)["t"]
            for g in garbage:
                page.evaluate("text => consoleSend(text)", g)
            page.wait_for_function(f"consoleStats.rejectedTotal >= {before + len(garbage)}", timeout=30000)
            r = _wait_sim(page, lambda r: r["t"] > t_before + 0.05, 5.0)
            assert r["mode"] == "shared" and r["seed"] == 0 and r["trial"] == 1

            # shared mode: a moment of steering, then the clutch released: no input; the assistant
            # grasps and turns the valve by itself
            page.keyboard.down("Space")
            page.keyboard.down("KeyE")
            _wait_sim(page, lambda r: r["engaged"] and r["target"] is not None, 3.0)
            page.keyboard.up("KeyE")
            page.keyboard.up("Space")
            r = _wait_sim(page, lambda r: r["mode"] == "shared" and not r["clutch"], 2.0)
            # the page's frame rate while the loop runs: FPS_WINDOW [s] of wall time, nothing else
            # happening (the synthetic pixel-ratio drive comes last), counted in the page
            fps = _page_rates(page, FPS_WINDOW)
            assert fps["renders"] > 0 and fps["loop"] > 0, fps
            r = _wait_sim(page, lambda r: r["valve_deg"] >= r["target_deg"] - 15.0, 20.0)
            if os.environ.get("TELEASSIST_CONSOLE_SCREENSHOT"):
                page.screenshot(path=os.environ["TELEASSIST_CONSOLE_SCREENSHOT"])
            _wait_sim(page, lambda r: not r["grasped"][0], 10.0)  # it lets go at the end

            # teleop: hold the clutch and E (up): the target rises at 0.2 m/s and the hand follows
            page.keyboard.press("Digit1")
            _wait_sim(page, lambda r: r["mode"] == "teleop", 2.0)
            z0 = _readout(page)["hand"][0][2]
            page.keyboard.down("Space")
            page.keyboard.down("KeyE")
            r = _wait_sim(page, lambda r: r["target"] is not None and r["target"][0][2] > z0 + 0.08, 3.0)
            page.keyboard.up("KeyE")
            r = _wait_sim(page, lambda r: r["hand"][0][2] > z0 + 0.06, 3.0)
            assert r["engaged"] and r["link"], r
            # taps of D (sideways) for the latency: each press and release is one change
            for _ in range(8):
                page.keyboard.down("KeyD")
                page.wait_for_timeout(60)
                page.keyboard.up("KeyD")
                page.wait_for_timeout(60)
            page.wait_for_timeout(300)
            acks = [a for a in page.evaluate("consoleStats.acks") if a[1] is not None]
            lat, server_lat = [a[1] for a in acks], [a[2] for a in acks]
            assert len(lat) >= 4
            page.keyboard.up("Space")

            # the software page's pixel ratio adapts: rendering frames that miss the display's next
            # frame (33 ms apart) lower it to the floor (180 canvas rows: 0.25 in this 720 px
            # window) and no further; frames that fit (16.7 ms), 4 windows in a row each step, raise it to 1; the readout says so
            # s0: the start scale, set in the same synchronous call (no page frame can adapt it in between)
            adapt = """([interval, n, s0]) => { if (s0 !== undefined) setPixelScale(s0);
                var t = scaleWindow0; renderedFrames = 0; lateFrames = 0; calmWindows = 0;
                for (var i = 0; i < n; i++) { renderedLast = true; adaptScale(t += interval, interval); } return pixelScale; }"""
            scale0 = page.evaluate("pixelScale")  # where the page's own frames took it
            assert page.evaluate("consoleStats.adaptiveScale") and 0.25 <= scale0 <= 1
            assert page.evaluate(adapt, [33.3, 16, 0.4]) == pytest.approx(0.32)  # one 500 ms window: 0.4 x 0.8
            assert page.evaluate(adapt, [33.3, 300]) == pytest.approx(180 / 720)
            assert page.evaluate(adapt, [16.7, 3000]) == pytest.approx(1.0)
            page.wait_for_function("document.getElementById('r-scale').textContent.startsWith('1.00 (adaptive')", timeout=10000)
            page.evaluate(f"setPixelScale({scale0}); scaleWindow0 = performance.now(); renderedFrames = 0; lateFrames = 0; calmWindows = 0")

            # the mode switch
            page.keyboard.press("Digit3")
            _wait_sim(page, lambda r: r["mode"] == "autonomous", 2.0)

            # a new seeded scene (the next seed), in the mode the page left
            scene = page.evaluate("consoleStats.scene")
            page.keyboard.press("KeyN")
            page.wait_for_function(f"consoleStats.scene > {scene} && consoleStats.readout.seed === 1", timeout=180000)
            assert _readout(page)["trial"] == 2 and _readout(page)["mode"] == "autonomous"
            assert session.trials[0]["end"] == "reset" and session.trials[0]["seed"] == 0
            # nothing came from the network: every request went to the console (data: and blob: URLs
            # are the page's own memory)
            outside = [u for u in requests if not u.startswith(url) and not u.startswith(("data:", "blob:"))]
            assert not outside, f"requests outside the console {url}: {outside} (all: {requests})"
        finally:
            browser.close()

    print(
        f"\nconsole: key press -> first torque using it: median {np.median(lat):.1f} ms (n = {len(lat)}, max {np.max(lat):.1f}; "
        f"of which message arrival -> torque {np.median(server_lat):.1f} ms); "
        f"page, {fps['wall']:.1f} s while the loop ran: {fps['renders']:.1f} scene renders/s ({fps['drawn']:.1f} states drawn/s of "
        f"{fps['received']:.1f} received/s; {fps['raf']:.1f} animation frames/s; pixel ratio {fps['scale']:.2f}, {fps['changes']} changes), "
        f"loop {fps['loop']:.2f}x real time; load average {load0:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )
    summary = session.trials[0]
    assert summary["end"] == "reset" and summary["seed"] == 0
    from teleassist.scenarios import load_task
    from teleassist.scenarios.demofile import demonstrations_from_log
    from teleassist.sim import Log
    from teleassist.viz.replay import scene_from_log

    log = Log.load(summary["log"])
    for key in ("t", "q", "tau", "hand_pos", "cmd_pos", "link_up", "stiffness", "authority", "console_mode"):
        assert key in log
    modes = set(np.unique(log["console_mode"]).tolist())
    assert modes == {0.0, 1.0, 2.0}  # teleop, autonomous, shared (MODES order)
    assert np.degrees(log["valve_angle"].max() - log.header["target_turn"]) >= -15.0  # turned by the assistant
    assert log.header["condition"] == "console" and log.header["console"]["rejected_messages"]["not_controller"] >= 2
    json.dumps(log.header)
    assert scene_from_log(log).t.shape == log["t"].shape  # replayable
    assert len(demonstrations_from_log(load_task("valve_turn"), log)) == 1  # learnable
