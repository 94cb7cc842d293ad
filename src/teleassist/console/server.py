"""The console's server: one page and one WebSocket, on the ``websockets`` package (no other server).

``GET /`` is the page, ``GET /meshcat.js`` meshcat's viewer bundle (shipped inside the ``meshcat``
package: the page loads nothing from the network), ``/ws`` the WebSocket. It listens on loopback
unless told otherwise (:class:`ConsoleServer` refuses another address without ``allow_remote``).
Requests whose ``Host`` is not this server (DNS rebinding) and WebSocket handshakes whose ``Origin``
is another site (a page elsewhere driving the robot) are refused with 403.

The first page to connect controls; later ones watch (they get the same frames; their control
messages are counted as ``not_controller`` and ignored) and may ``take`` control once it is free.
Every message is validated by :func:`teleassist.console.protocol.parse`; a rejected one is counted
by reason (:attr:`ConsoleSession.rejected`, shown on the page and written in the log header) and
dropped. A per-client rate limit drops floods. Nothing a client sends can stop the loop.

The link is *up* while the controlling page is connected and has sent something in the last
``link_timeout`` seconds (the page sends its input state every 100 ms); the watchdog turns that into
``link`` events for the operator, applied at a tick like every other event.
"""

from __future__ import annotations

import asyncio
import base64
import ipaddress
import json
import os
import sys
import threading
import time
from importlib import resources
from typing import Any

from ..errors import InputError
from .protocol import Rejected, parse
from .session import ConsoleSession
from .view import SceneView, robot_commands

__all__ = ["ConsoleServer", "is_loopback"]


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) only listens on this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _Client:
    def __init__(self, ws, role: str, lite: bool = False) -> None:
        self.ws, self.role, self.lite = ws, role, lite
        self.scene_sent = -1
        self.robot_sent = False
        self.tokens, self.refill = 100.0, time.monotonic()
        self.last_message = time.monotonic()
        self.acks: list = []  # latency records not yet sent (the controlling page only)


class ConsoleServer:
    """Serve a :class:`ConsoleSession` to a browser.

    Args:
        session: the session (its simulation thread is started by :meth:`start` / :meth:`serve`).
        host, port: where to listen (``port=0``: any free port; read :attr:`port`).
        allow_remote: required to listen on anything but loopback (the console then controls a
            robot from the network: a warning is printed).
        link_timeout: [s] silence after which the controlling page's link is down.
        max_rate: [messages/s] per client; beyond it messages are dropped as ``flood``.
        mesh_cell: [m] > 0 sends the robot's meshes vertex-clustered into cubes of that side
            (:func:`teleassist.console.view.decimate`; 1 cm halves Talos's triangles); 0 sends them
            whole.
        lite_cell: [m] the same for a page that renders in software (it says so when it connects,
            ``/ws?view=lite``): 5 cm leaves Talos ~10 000 triangles, which headless Chromium's
            SwiftShader draws at the loop's frame rate (77 000 at 1 cm: 6 frames/s, and the page's
            main thread then held key presses back ~55 ms; ``benchmarks/console_page.py``); the
            fallback of ``lite_triangles``.
        lite_triangles: > 0: a software-rendering page gets the robot simplified to about that
            many triangles instead (quadric edge collapse, :func:`teleassist.console.view.simplify`,
            the optional ``fast-simplification`` package; without it ``lite_cell`` applies). A
            SwiftShader frame costs ~1 ms per 1 000 triangles and barely depends on draw calls
            (measured in the page, session 8): 6 000 instead of the 5 cm clustering's 15 000.
    """

    def __init__(
        self,
        session: ConsoleSession,
        host: str = "127.0.0.1",
        port: int = 8765,
        allow_remote: bool = False,
        link_timeout: float = 1.0,
        max_rate: float = 200.0,
        mesh_cell: float = 0.0,
        lite_cell: float = 0.05,
        lite_triangles: int = 6000,
    ) -> None:
        if not is_loopback(host) and not allow_remote:
            raise InputError(f"--host: {host} is not a loopback address; the console drives a robot: pass --allow-remote to listen on it")
        self.session = session
        self.host, self.port = host, int(port)
        self.allow_remote = bool(allow_remote)
        self.link_timeout = float(link_timeout)
        self.max_rate = float(max_rate)
        self.clients: list[_Client] = []
        self.controller: _Client | None = None
        self._link = False
        self._view: SceneView | None = None
        self._robot_blobs, self._robot_body = robot_commands(session.robot, mesh_cell)
        self.lite_cell = float(lite_cell)
        self.lite_triangles = int(lite_triangles)
        self._lite_blobs: list[bytes] | None = None  # built when a software-rendering page first connects
        self._page = resources.files("teleassist.console").joinpath("page.html").read_bytes()
        from meshcat.servers.zmqserver import VIEWER_ROOT

        with open(os.path.join(VIEWER_ROOT, "main.min.js"), "rb") as f:
            self._meshcat_js = f.read()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._published: asyncio.Event | None = None  # set when the loop publishes a snapshot
        self._thread: threading.Thread | None = None
        self._bound = threading.Event()
        self.sim_thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    # -- HTTP -----------------------------------------------------------------------------------

    def _allowed_hosts(self) -> set[str]:
        p = self.port
        return {f"127.0.0.1:{p}", f"localhost:{p}", f"[::1]:{p}", f"{self.host}:{p}"}

    def _process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        def respond(status: int, reason: str, body: bytes, ctype: str):
            headers = Headers(
                [("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff")]
            )
            return Response(status, reason, headers, body)

        host = request.headers.get("Host", "")
        if not self.allow_remote and host not in self._allowed_hosts():
            return respond(403, "Forbidden", b"teleassist console: unknown Host\n", "text/plain")
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            origin = request.headers.get("Origin")
            if origin is not None and not self.allow_remote and origin.removeprefix("http://") not in self._allowed_hosts():
                return respond(403, "Forbidden", b"teleassist console: cross-origin WebSocket refused\n", "text/plain")
            return None  # the WebSocket handshake goes on
        if path in ("/", "/index.html"):
            return respond(200, "OK", self._page, "text/html; charset=utf-8")
        if path == "/meshcat.js":
            return respond(200, "OK", self._meshcat_js, "application/javascript")
        return respond(404, "Not Found", b"not found\n", "text/plain")

    # -- WebSocket ------------------------------------------------------------------------------

    def _reject(self, reason: str) -> None:
        self.session.rejected[reason] += 1

    def _rate_ok(self, client: _Client) -> bool:
        now = time.monotonic()
        client.tokens = min(100.0, client.tokens + (now - client.refill) * self.max_rate)
        client.refill = now
        if client.tokens < 1.0:
            return False
        client.tokens -= 1.0
        return True

    async def _send_hello(self, client: _Client) -> None:
        s = self.session
        await client.ws.send(
            json.dumps(
                {
                    "type": "hello",
                    "role": client.role,
                    "task": s.task.name,
                    "hands": list(s.task.hands),
                    "speed": s.operator.speed,
                    "engaged_in_command": bool(getattr(s.operator, "spec")()["engaged_in_command"]),
                }
            )
        )

    async def _handler(self, ws) -> None:
        role = "control" if self.controller is None else "watch"
        path = getattr(getattr(ws, "request", None), "path", "") or ""
        client = _Client(ws, role, lite="view=lite" in path.partition("?")[2].split("&"))
        self.clients.append(client)
        if role == "control":
            self.controller = client
        try:
            await self._send_hello(client)
            async for message in ws:
                try:
                    self._on_message(client, message)
                except Exception:  # never let a message end the connection, let alone the loop
                    self._reject("malformed")
                if client.role == "control":
                    client.last_message = time.monotonic()
        except Exception:
            pass  # the connection closed (or broke): the watchdog takes the link down
        finally:
            self.clients.remove(client)
            if self.controller is client:
                self.controller = None

    def _on_message(self, client: _Client, message: Any) -> None:
        if not self._rate_ok(client):
            self._reject("flood")
            return
        try:
            event, seq, stamp = parse(message)
        except Rejected as r:
            self._reject(r.reason)
            return
        if event["type"] == "take":
            if self.controller is None:
                client.role, self.controller = "control", client
                asyncio.ensure_future(self._send_hello(client))
            elif self.controller is not client:
                self._reject("not_controller")
            return
        if client is not self.controller:
            self._reject("not_controller")
            return
        self.session.operator.submit(event, seq, stamp)

    # -- periodic tasks -------------------------------------------------------------------------

    async def _watchdog(self) -> None:
        while True:
            c = self.controller
            up = c is not None and time.monotonic() - c.last_message < self.link_timeout
            if up != self._link:
                self._link = up
                self.session.operator.submit({"type": "link", "up": up})
            await asyncio.sleep(0.02)

    async def _send_scene(self, client: _Client) -> None:
        view = self._view
        if not client.robot_sent:
            blobs = self._robot_blobs
            if client.lite and (self.lite_cell > 0 or self.lite_triangles > 0):
                if self._lite_blobs is None:
                    self._lite_blobs = robot_commands(self.session.robot, self.lite_cell, self.lite_triangles)[0]
                blobs = self._lite_blobs
            for blob in blobs:
                await client.ws.send(blob)
            client.robot_sent = True
        await client.ws.send(json.dumps({"type": "scene_begin", "scene": view.scene_id}))
        for blob in view.commands:
            await client.ws.send(blob)
        snap = self.session.snapshot
        await client.ws.send(
            json.dumps({"type": "scene", "scene": view.scene_id, "nodes": view.nodes, "targets": view.target_nodes, "camera": json.loads(view.camera(snap.hand_pos))})
        )
        client.scene_sent = view.scene_id

    def _notify(self) -> None:
        """The loop published a snapshot (called in the simulation thread)."""
        loop, published = self._loop, self._published
        if loop is not None and published is not None:
            try:
                loop.call_soon_threadsafe(published.set)
            except RuntimeError:
                pass  # the server's loop has closed

    async def _broadcast(self) -> None:
        period = 1.0 / self.session.view_rate
        last = None
        while True:
            # each snapshot as soon as the loop publishes it (polling at the server's own deadlines
            # beat against the loop's publishing: 21-30 of its ~45 snapshots/s reached the page
            # under load); at least once a period for the errors, acks and new clients
            try:
                await asyncio.wait_for(self._published.wait(), period)
            except asyncio.TimeoutError:
                pass
            self._published.clear()
            s = self.session
            snap, trial = s.snapshot, s.trial
            if s.error is not None:
                msg = json.dumps({"type": "error", "message": f"{type(s.error).__name__}: {s.error}"})
                for c in list(self.clients):
                    await _safe_send(c, msg)
                continue
            if snap is None or trial is None or snap.scene_id != trial.scene_id:
                continue
            if self._view is None or self._view.scene_id != trial.scene_id:
                view = SceneView(self._robot_body, trial.objects, trial.frames, trial.hands)
                view.scene_id = trial.scene_id
                self._view = view
            view = self._view
            key = (id(snap), len(s.acks), sum(s.rejected.values()), len(s.trials), len(self.clients))
            if key == last:
                continue  # nothing new since the last frame (the loop has not published)
            last = key
            tf = base64.b64encode(view.frame(snap).tobytes()).decode("ascii")
            acks = []
            while s.acks:
                acks.append(s.acks.popleft())
            if self.controller is not None:
                self.controller.acks += acks  # kept until a frame carries them to the page
            readout = dict(snap.readout)
            readout["rejected"] = dict(s.rejected)
            readout["trials"] = s.trials[-3:]
            readout["watchers"] = sum(1 for c in self.clients if c.role == "watch")
            base = {"type": "frame", "scene": view.scene_id, "tf": tf, "show_target": snap.target is not None, "readout": readout}
            for c in list(self.clients):
                try:
                    if c.scene_sent != view.scene_id:
                        await self._send_scene(c)
                    msg = dict(base, role=c.role, acks=c.acks)
                    if await _safe_send(c, json.dumps(msg)):
                        c.acks = []
                except Exception:
                    pass  # a broken client is dropped by its handler

    # -- lifecycle ------------------------------------------------------------------------------

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        self._published = asyncio.Event()
        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._process_request,
            max_size=64 * 1024,
            max_queue=64,
            compression=None,
            ping_interval=None,
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._bound.set()
            tasks = [asyncio.ensure_future(self._watchdog()), asyncio.ensure_future(self._broadcast())]
            try:
                await self._stop.wait()
            finally:
                for t in tasks:
                    t.cancel()

    def _start_sim(self) -> None:
        if self.sim_thread is None:
            self.sim_thread = self.session.start()

    def start(self) -> str:
        """Start the server thread, then the simulation thread; returns the page's URL."""
        self.bind_error = None
        # The simulation thread holds the GIL between its C calls; hand it over every 1 ms instead of
        # 5 so that a message waits less for the server thread (measured: benchmarks/console.py).
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, 1e-3))
        self._thread = threading.Thread(target=self._run_loop, name="teleassist-console-server", daemon=True)
        self._thread.start()
        self._bound.wait(30)
        if self.bind_error is not None or not self._bound.is_set():
            raise InputError(f"--port: cannot listen on {self.host}:{self.port} ({self.bind_error or 'timed out'})")
        self.session.on_publish.append(self._notify)
        self._start_sim()
        return self.url

    def _run_loop(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._main())
        except OSError as err:  # the port is taken: start() reports it
            self.bind_error = err
        finally:
            self._bound.set()
            self._loop.close()

    def serve(self, on_ready=None) -> None:
        """Run in the calling thread until :meth:`stop` (Ctrl-C: the caller stops it)."""
        self.start()
        if on_ready is not None:
            on_ready(self.url)
        while self._thread.is_alive() and not self.session.done:
            self._thread.join(0.2)

    def stop(self) -> None:
        """End the session (the current trial's log is saved) and the server."""
        self.session.stop()
        if self._notify in self.session.on_publish:
            self.session.on_publish.remove(self._notify)
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
        if self.sim_thread is not None:
            self.sim_thread.join(10)
        if getattr(self, "_switch_interval", None) is not None:
            sys.setswitchinterval(self._switch_interval)


async def _safe_send(client: _Client, message) -> bool:
    """Send unless the client is not keeping up (then this frame is skipped for it: a page that
    renders slowly gets fewer, fresh frames rather than a growing queue of old ones)."""
    transport = getattr(client.ws, "transport", None)
    if transport is not None and transport.get_write_buffer_size() > 64 * 1024:
        return False
    await client.ws.send(message)
    return True
