"""`gbpswarm watch`: a live view of a running swarm, as a read-only Zenoh observer.

The watcher opens a client session to the swarm's hub, learns the run from its announcement
(`gbpswarm/<run>/spec`), and only subscribes: to the hosts' telemetry. It never publishes. It
serves one self-contained page on http://127.0.0.1:PORT/ (standard-library HTTP server): the
replay page's view (sim.view.replay: the same drawing code) fed live instead of from a file. The map
shows the true field, the robots, the paths so far, the planned horizons and goals, the radio
links (robots within r_C) and the r_C and r_S circles, each with its toggle; beside it the truth
or the belief of the field of a robot the replay keeps (`run.replay_robots`,
sim.run.settings.replay_robot_ids) at the latest belief sample; under both the coverage and RMS curves
so far. The watcher computes coverage and RMS_psi itself, with sim.world.metrics, from the metric
figures of every robot's belief that the hosts report at each metric sample (the central-fusion
bound needs every measurement, so it is not drawn). Only the kept robots' beliefs travel, at the
replay's belief cadence (`run.replay_beliefs_period_s`); the page's meta.belief_robots names them.

/events streams the run as server-sent events, one JSON object each:

    {"kind": "history", "run", "feed", "t": [...], "p": packed float32 (frames, robots, 2),
     "plans", "goals", "belief", "series", "done"}   first, to every listener: the run so far
    {"kind": "step", "f": frame index, "step", "t", "p": [x0, y0, x1, ...],
     "plans": [...], "goals": [...],            at record frames
     "sample": {"time_s", "coverage", "rms", "found_fraction"},     at metric samples
     "belief": {"t", "robots", "psi", "visited"}}                  at belief samples
    {"kind": "done"}                             the last step is in, or every robot ended

A belief holds the kept robots' beliefs, (kept robots, cells) uint8 packed as replay.pack, a
robot at its row of "robots" (= meta.belief_robots, ascending ids): "psi" the levels the hosts
sent (psi * 255 rounded), "visited" 1 for a cell the robot has visited, else 0; a kept robot no
host reported that step (its host is gone) shows psi 255, nothing visited. A run that keeps no
robot's belief (run.replay_robots = 0) sends none.

Positions are in metres (null: a robot not heard from yet). A listener that falls behind gets a
fresh history instead of the steps it missed. A watcher that joins a run late starts its paths and
curves where it joined.

Test hook, on the page once it is ready (`document.body.dataset.ready == "1"`), its data
properties updated at every redraw:

    window.gbpswarmWatch = {
      frames, frame: {index, t, positions} | null, links: [[i, j], ...], toggles, belief,
      belief_sample, belief_time, belief_robots, belief_kept, samples, done, connected, renders,
      series() -> {time_s, coverage, rms, found_fraction}, setToggle(name, on),
      selectBelief("truth" | i), robotPixel(i), worldToPixel(x_m, y_m), geometry(),
    }

`belief`, `belief_robots` and `belief_kept` are as in the replay's hook (sim.view.replay): the
selected robot's id or "truth", the kept robots' ids, whether the selected robot's is kept.
"""

from __future__ import annotations

import asyncio
import json
import math
import queue
import threading
import time
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from transport.codec import CodecError, decode_record
from transport.keys import telemetry_key
from transport.zenoh import TlsFiles, TransportError, ZenohTransport, open_client

from ..run.certs import WATCH, certificate_files
from ..run.settings import replay_robot_ids, schedule
from ..run.launch import spec_key
from ..world.metrics import BeliefFigures, Metrics
from ..run.records import RecordError, spec_record, step_figures, telemetry_record
from .replay import SCRIPT_START, VIEW_SCRIPT, field_data, pack, page_asset, render_page, scenario_meta
from ..scenario import Scenario, scenario_from_dict
from ..world.world import World

SPEC_TIMEOUT_S = 30.0
STALE_S = 2.0  # a step some robots never reported (their host died) is shown without them after this
QUEUE_LIMIT = 200


def number(value: float, digits: int) -> float | None:
    """Rounded, and None (JSON null) if not finite."""
    return round(value, digits) if math.isfinite(value) else None


def flat(values: np.ndarray, digits: int) -> list:
    """Rounded and flattened, NaN as None: compact JSON."""
    return [number(v, digits) for v in np.asarray(values, dtype=float).ravel().tolist()]


class Feed:
    """The run as heard so far, merged from every host's telemetry, streamed to any number of
    HTTP listeners. Telemetry comes in on the event loop, listeners on HTTP threads: one lock."""

    def __init__(self, scenario: Scenario, run: str, truth: np.ndarray):
        self.run = run
        self.id = f"{run}/{uuid.uuid4().hex[:8]}"  # a page that reconnects to another watcher reloads
        self.n_robots = scenario.robots.count
        self.cells = truth.size
        self.dt_s = scenario.run.dt_s
        self.last_step = schedule(scenario)[0] - 1
        self.belief_robots = replay_robot_ids(scenario)
        self.metrics = Metrics(2.0 * scenario.robots.radius_m, self.n_robots)
        self.positions = np.full((self.n_robots, 2), np.nan)
        self.times: list[float] = []
        self.frames: list[np.ndarray] = []
        self.plans: list | None = None
        self.goals: list | None = None
        self.belief: dict | None = None
        self.series: dict[str, list] = {"time_s": [], "coverage": [], "rms": [], "found_fraction": []}
        self.done = False
        self._finished: set[int] = set()
        self._pending: dict[int, tuple[float, dict]] = {}
        self._published = -2
        self._listeners: list[queue.Queue] = []
        self._lock = threading.Lock()

    def add(self, record: dict) -> None:
        """A host's record; publishes, in step order, every step now complete."""
        with self._lock:
            if "final" in record:
                self._finished.update(int(robot) for robot in record["final"])
                if len(self._finished) >= self.n_robots:
                    self._flush(math.inf)
                    self._finish()
                return
            step = record.get("step")
            if not isinstance(step, int) or "positions" not in record or step <= self._published:
                return
            self._pending.setdefault(step, (time.monotonic(), {}))[1][record.get("host")] = record
            self._flush(time.monotonic())

    def flush_stale(self) -> None:
        """Publish the steps that waited STALE_S for robots that are gone."""
        with self._lock:
            self._flush(time.monotonic())

    def _flush(self, now: float) -> None:
        while self._pending:
            step = min(self._pending)
            since, records = self._pending[step]
            if sum(len(r["robots"]) for r in records.values()) < self.n_robots and now - since < STALE_S:
                return
            del self._pending[step]
            self._publish(step, list(records.values()))

    def _publish(self, step: int, records: list[dict]) -> None:
        """Merge one step of every host (as the launcher's Recorder does) and send it."""
        n = self.n_robots
        t = round((step + 1) * self.dt_s, 10)
        plans = goals = None
        for record in records:
            robots = record["robots"]
            self.positions[robots] = record["positions"]
            if "plans" in record:
                if plans is None:
                    plans = np.full((n,) + record["plans"].shape[1:], np.nan)
                    goals = np.full((n, 2), np.nan)
                plans[robots], goals[robots] = record["plans"], record["goals"]
        figures = [part for part in (step_figures(record, self.cells) for record in records) if part is not None]
        beliefs = self._beliefs(records)
        message: dict = {"kind": "step", "f": len(self.times), "step": step, "t": t, "p": flat(self.positions, 3)}
        self.times.append(t)
        self.frames.append(self.positions.astype(np.float32))
        self._published = step
        if plans is not None:
            self.plans = message["plans"] = flat(plans, 2)
            self.goals = message["goals"] = flat(goals, 2)
        if figures:
            sample = self.metrics.sample(t, BeliefFigures.joined(figures, self.cells))
            point = {"time_s": t, "coverage": number(sample.coverage, 7), "rms": number(sample.rms, 7),
                     "found_fraction": number(sample.found_fraction, 7)}
            for key, value in point.items():
                self.series[key].append(value)
            message["sample"] = point
        if beliefs is not None:
            psi, seen = beliefs
            self.belief = message["belief"] = {"t": t, "robots": self.belief_robots.tolist(), "psi": pack(psi), "visited": pack(seen)}
        self._send(json.dumps(message, separators=(",", ":"), allow_nan=False))
        if step >= self.last_step:
            self._finish()

    def _beliefs(self, records: list[dict]) -> tuple[np.ndarray, np.ndarray] | None:
        """The kept robots' beliefs that one step's reports carry, (kept robots, cells) uint8 in
        `belief_robots` order: psi levels as sent, visited flags unpacked to 0 or 1; a kept robot
        none of them names shows psi 255 and nothing visited. None if no report carries beliefs."""
        parts = [record for record in records if "belief_robots" in record]
        kept = self.belief_robots
        if not parts or not kept.size:
            return None
        psi = np.full((kept.size, self.cells), 255, dtype=np.uint8)
        seen = np.zeros((kept.size, self.cells), dtype=np.uint8)
        for record in parts:
            ids = record["belief_robots"]
            rows = np.minimum(np.searchsorted(kept, ids), kept.size - 1)
            ours = kept[rows] == ids  # a robot this run does not keep has no row
            psi[rows[ours]] = record["psi_levels"][ours]
            seen[rows[ours]] = np.unpackbits(record["visited_bits"][ours].astype(np.uint8), axis=-1, count=self.cells)
        return psi, seen

    def _finish(self) -> None:
        if not self.done:
            self.done = True
            self._send('{"kind":"done"}')

    def _history(self) -> str:
        frames = np.array(self.frames, dtype="<f4").reshape(len(self.frames), self.n_robots, 2)
        return json.dumps({
            "kind": "history", "run": self.run, "feed": self.id, "t": self.times, "p": pack(frames), "plans": self.plans,
            "goals": self.goals, "belief": self.belief, "series": self.series, "done": self.done,
        }, separators=(",", ":"), allow_nan=False)

    def _send(self, text: str) -> None:
        for listener in self._listeners:
            if listener.qsize() >= QUEUE_LIMIT:
                while not listener.empty():
                    listener.get_nowait()
                listener.put(self._history())
            else:
                listener.put(text)

    def listen(self) -> queue.Queue:
        """A new listener's queue: the history first, then every step after it."""
        listener: queue.Queue = queue.Queue()
        with self._lock:
            listener.put(self._history())
            self._listeners.append(listener)
        return listener

    def forget(self, listener: queue.Queue) -> None:
        with self._lock:
            self._listeners.remove(listener)

    def close(self) -> None:
        """End every listener's stream."""
        with self._lock:
            for listener in self._listeners:
                listener.put(None)


CONTROLS = page_asset("live_controls.html")
LIVE_DATA = page_asset("live_data.js")
LIVE_FEED = page_asset("live_feed.js")
LIVE_SCRIPT = SCRIPT_START + LIVE_DATA + VIEW_SCRIPT + LIVE_FEED


def page(scenario: Scenario, feed: Feed, image: np.ndarray) -> str:
    """The live page: the replay's page and view, with the run's facts and field embedded."""
    run = feed.run
    meta = scenario_meta({"scenario": scenario.to_dict()}, run)
    n_steps, _ = schedule(scenario)
    meta.update({"run": run, "feed": feed.id, "n_robots": scenario.robots.count, "duration_s": round(n_steps * scenario.run.dt_s, 10),
                 "steps": n_steps + 1, "belief_robots": feed.belief_robots.tolist()})
    field, cells = field_data(np.asarray(image, dtype=np.float64), meta["size_m"], meta["cell_m"])
    data = {"meta": meta, "field": field, "cells_truth": cells}
    return render_page(data, f"gbpswarm live: {meta['name']}", CONTROLS, LIVE_SCRIPT, f"run {run}")


class PortTaken(ValueError):
    """The page's port cannot be bound (taken, or not allowed)."""


def bind_page_port(port: int) -> ThreadingHTTPServer:
    """The page's HTTP socket on 127.0.0.1 only, bound before anything else, so that a taken
    port is said at once rather than after the swarm is found."""
    try:
        return ThreadingHTTPServer(("127.0.0.1", port), BaseHTTPRequestHandler)
    except OSError as error:
        raise PortTaken(f"cannot serve the page on 127.0.0.1:{port} ({error.strerror}): pick another --port, or 0 for any free one") from None


def serve(server: ThreadingHTTPServer, feed: Feed, html: str) -> None:
    """Serve the page and its feed from `server` in a daemon thread."""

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
                            if text is None:
                                return
                            self.wfile.write(f"data: {text}\n\n".encode())
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass
                finally:
                    feed.forget(listener)
            else:
                self.send_error(404)

    server.RequestHandlerClass = Handler
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()


async def watch(
    connect: str, port: int, run: str | None = None, ready=None, stop: asyncio.Event | None = None, tls: Path | None = None
) -> None:
    """Observe the swarm at `connect` until `stop` is set (or forever); `ready(url)` is called
    once the page is served. With `tls`, a directory holding the swarm's ca.pem and the
    watchers' certificate (sim.run.certs), which may listen but never publish."""
    files = certificate_files(tls, WATCH) if tls is not None else None
    server = bind_page_port(port)
    try:
        await _watch(server, connect, run, ready, stop, files)
    finally:
        server.server_close()


async def _watch(
    server: ThreadingHTTPServer, connect: str, run: str | None, ready, stop: asyncio.Event | None, tls: TlsFiles | None
) -> None:
    found: list[dict] = []
    announced = asyncio.Event()
    with ZenohTransport(open_client(connect, tls)) as transport:

        def on_spec(key: str, payload: bytes) -> None:
            try:
                record = spec_record(decode_record(payload))
            except (CodecError, RecordError):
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
        world = World(scenario)
        feed = Feed(scenario, record["run"], world.truth)

        cells = world.truth.size

        def on_telemetry(key: str, payload: bytes) -> None:
            try:
                record = telemetry_record(decode_record(payload), scenario.robots.count, cells)
            except (CodecError, RecordError):
                return
            feed.add(record)

        transport.subscribe(telemetry_key(record["run"], "*"), on_telemetry)
        serve(server, feed, page(scenario, feed, world.image))
        stop = stop or asyncio.Event()
        try:
            if ready is not None:
                ready(f"http://127.0.0.1:{server.server_address[1]}/")
            while not stop.is_set():
                try:
                    await asyncio.wait_for(stop.wait(), timeout=STALE_S / 4)
                except asyncio.TimeoutError:
                    feed.flush_stale()
        finally:
            feed.close()
            server.shutdown()
