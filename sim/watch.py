"""`gbpswarm watch`: a live view of a running swarm, as a read-only Zenoh observer.

The watcher opens a client session to the swarm's hub, learns the run from its announcement
(`gbpswarm/<run>/spec`), and only subscribes: to the hosts' telemetry. It never publishes. It
serves one page on http://127.0.0.1:PORT/ (standard-library HTTP server) and streams the swarm
as server-sent events on /events: one JSON object per step with the time and every robot's
position (and planned path and goal when the hosts recorded them).
"""

from __future__ import annotations

import asyncio
import base64
import io
import json
import queue
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from transport.codec import CodecError, decode_record
from transport.keys import telemetry_key
from transport.zenoh import TransportError, ZenohTransport, open_client

from .launch import spec_key
from .scenario import scenario_from_dict
from .world import true_image

SPEC_TIMEOUT_S = 30.0


class Feed:
    """Steps merged from every host's telemetry, handed to any number of HTTP listeners."""

    def __init__(self, n_robots: int, dt_s: float):
        self.n_robots = n_robots
        self.dt_s = dt_s
        self._steps: dict[int, dict] = {}
        self._listeners: list[queue.Queue] = []
        self._lock = threading.Lock()
        self.latest: dict | None = None

    def add(self, record: dict) -> None:
        """On the event loop: merge a host's record; publish the step once every robot is in."""
        step = record.get("step")
        if not isinstance(step, int) or "positions" not in record:
            return
        merged = self._steps.setdefault(step, {"robots": {}})
        for index, robot in enumerate(record["robots"].tolist()):
            entry = {"p": record["positions"][index].round(3).tolist()}
            if "plans" in record:
                entry["plan"] = record["plans"][index].round(2).tolist()
                entry["goal"] = record["goals"][index].round(2).tolist()
            merged["robots"][robot] = entry
        if len(merged["robots"]) >= self.n_robots:
            del self._steps[step]
            for stale in [s for s in self._steps if s < step]:
                del self._steps[stale]
            frame = {"t": round((step + 1) * self.dt_s, 3), "robots": [merged["robots"][r] for r in sorted(merged["robots"])]}
            self.latest = frame
            text = json.dumps(frame)
            with self._lock:
                for listener in self._listeners:
                    if listener.qsize() < 100:
                        listener.put(text)

    def listen(self) -> queue.Queue:
        listener: queue.Queue = queue.Queue()
        with self._lock:
            self._listeners.append(listener)
            if self.latest is not None:
                listener.put(json.dumps(self.latest))
        return listener

    def forget(self, listener: queue.Queue) -> None:
        with self._lock:
            self._listeners.remove(listener)


def page(scenario, field_png: str) -> str:
    """The live page: the field, the robots, their plans and goals, redrawn on every event."""
    size = scenario.world.size_m
    radius = scenario.robots.radius_m
    title = f"{scenario.scenario.name or 'run'}: live"
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>body{{font-family:sans-serif;margin:16px;background:#f4f4f6}}canvas{{background:#fff;box-shadow:0 1px 4px #0003}}#info{{margin:8px 0}}</style>
</head><body>
<h2>{title}</h2><div id="info">waiting for the swarm...</div>
<canvas id="map" width="640" height="640"></canvas>
<script>
const size = {size}, radius = {radius};
const field = new Image(); field.src = "{field_png}";
const map = document.getElementById("map"), ctx = map.getContext("2d");
const info = document.getElementById("info");
const px = (x, y) => [x / size * map.width, map.height - y / size * map.height];
let frames = 0;
function draw(frame) {{
  ctx.drawImage(field, 0, 0, map.width, map.height);
  frame.robots.forEach((r, i) => {{
    const hue = (i * 137.5) % 360;
    if (r.plan) {{
      ctx.strokeStyle = `hsl(${{hue}},80%,40%)`; ctx.lineWidth = 2; ctx.beginPath();
      r.plan.forEach(([x, y], k) => {{ const [u, v] = px(x, y); k ? ctx.lineTo(u, v) : ctx.moveTo(u, v); }});
      ctx.stroke();
      const [gx, gy] = px(r.goal[0], r.goal[1]);
      ctx.fillStyle = `hsl(${{hue}},80%,40%)`; ctx.fillRect(gx - 3, gy - 3, 6, 6);
    }}
    const [u, v] = px(r.p[0], r.p[1]);
    ctx.fillStyle = `hsl(${{hue}},80%,50%)`; ctx.beginPath();
    ctx.arc(u, v, Math.max(3, radius / size * map.width), 0, 2 * Math.PI); ctx.fill();
  }});
  frames += 1;
  info.textContent = `t = ${{frame.t.toFixed(1)}} s, ${{frame.robots.length}} robots`;
  window.gbpswarmWatch = {{ frame, frames }};
}}
new EventSource("events").onmessage = (event) => draw(JSON.parse(event.data));
</script></body></html>"""


def field_data_url(scenario) -> str:
    from PIL import Image

    grey = np.flipud(np.round(true_image(scenario) * 255).astype(np.uint8))
    buffer = io.BytesIO()
    Image.fromarray(grey).save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def serve(feed: Feed, html: str, port: int) -> ThreadingHTTPServer:
    """The HTTP server, on 127.0.0.1 only, in a daemon thread."""

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):
            if self.path == "/":
                body = html.encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
            elif self.path == "/events":
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                listener = feed.listen()
                try:
                    while True:
                        try:
                            text = listener.get(timeout=1.0)
                        except queue.Empty:
                            self.wfile.write(b": keep-alive\n\n")
                        else:
                            self.wfile.write(f"data: {text}\n\n".encode())
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass
                finally:
                    feed.forget(listener)
            else:
                self.send_error(404)

    server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


async def watch(connect: str, port: int, run: str | None = None, ready=None, stop: asyncio.Event | None = None) -> None:
    """Observe the swarm at `connect` until `stop` is set (or forever); `ready(url)` is called
    once the page is served."""
    found: list[dict] = []
    announced = asyncio.Event()
    with ZenohTransport(open_client(connect)) as transport:

        def on_spec(key: str, payload: bytes) -> None:
            try:
                record = decode_record(payload)
            except CodecError:
                return
            if run is None or record.get("run") == run:
                found.append(record)
                announced.set()

        spec_subscription = transport.subscribe(spec_key(run or "*"), on_spec)
        try:
            await asyncio.wait_for(announced.wait(), timeout=SPEC_TIMEOUT_S)
        except asyncio.TimeoutError:
            raise TransportError(f"no swarm announced itself at {connect} within {SPEC_TIMEOUT_S:.0f} s") from None
        spec_subscription.undeclare()
        record = found[0]
        scenario = scenario_from_dict(record["scenario"], source=record["source"])
        feed = Feed(scenario.robots.count, scenario.run.dt_s)

        def on_telemetry(key: str, payload: bytes) -> None:
            try:
                feed.add(decode_record(payload))
            except CodecError:
                pass

        transport.subscribe(telemetry_key(record["run"], "*"), on_telemetry)
        server = serve(feed, page(scenario, field_data_url(scenario)), port)
        try:
            if ready is not None:
                ready(f"http://127.0.0.1:{server.server_address[1]}/")
            await (stop.wait() if stop is not None else asyncio.Event().wait())
        finally:
            server.shutdown()
            server.server_close()
