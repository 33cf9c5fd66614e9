"""`watch` follows a live multi-process swarm as a read-only observer, and its page shows what the
replay page shows: robots, paths, plans, goals, radio links, r_C and r_S circles, any robot's
belief, and the coverage and RMS curves, growing as the run goes.

The browser test drives a real headless chromium as tests/test_replay.py does (and is skipped,
with the reason, only when none is installed).
"""

from __future__ import annotations

import asyncio
import http.client
import json
import re
import socket
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest

import sim.view.watch
from sim.cli import main
from sim.run.settings import beliefs_every, record_every, replay_robot_ids, schedule
from sim.run.launch import run_distributed
from sim.world.metrics import BeliefFigures
from sim.run.records import figure_fields, step_record
from sim.view.watch import Feed, page, watch
from sim.world.world import World
from transport.zenoh import ZenohTransport

from conftest import free_endpoint
from test_replay import browser, needs_chromium, page_errors, requests_made, unpack  # noqa: F401 (browser: a fixture)

TOGGLES = ("paths", "plans", "goals", "links", "comm", "sensor")


@pytest.fixture
def scenario(tiny_scenario):
    """Four robots over two host processes for 3 simulated seconds, a metric sample every 0.5 s;
    they start with three pairs within r_C = 30 m and three beyond it. The replay keeps the
    beliefs of 2 of them (run.replay_robots), robots 0 and 3, one on each host, every 1 s."""
    scenario = tiny_scenario(**{"run.duration_s": 3.0, "run.metrics_period_s": 0.5, "run.replay_robots": 2})
    assert replay_robot_ids(scenario).tolist() == [0, 3] and beliefs_every(scenario) == 10
    return scenario


class ListeningOnly(ZenohTransport):
    """The watcher's transport, recording anything it would send."""

    sent: list[str] = []

    def publish(self, key, payload):
        ListeningOnly.sent.append(key)
        super().publish(key, payload)

    def declare_presence(self, key):
        ListeningOnly.sent.append(key)
        return super().declare_presence(key)


@contextmanager
def live_swarm(scenario, monkeypatch):
    """A swarm over two host processes and a watcher of it, both stopped on the way out; yields
    (the page's URL, a dict that gets the run's result once it ends, the swarm's thread)."""
    monkeypatch.setattr(sim.view.watch, "ZenohTransport", ListeningOnly)
    ListeningOnly.sent = []
    endpoint = free_endpoint()
    result: dict = {}
    swarm = threading.Thread(target=lambda: result.setdefault("run", run_distributed(scenario, 2, listen=endpoint)))
    swarm.start()
    urls, box = [], {}

    def observe():
        async def main():
            box["stop"] = asyncio.Event()
            box["loop"] = asyncio.get_running_loop()
            while True:
                try:
                    await watch(endpoint, 0, ready=urls.append, stop=box["stop"])
                    return
                except Exception:  # the hub may not be up yet
                    if box["stop"].is_set():
                        return
                    await asyncio.sleep(0.1)

        asyncio.run(main())

    observer = threading.Thread(target=observe)
    observer.start()
    try:
        deadline = time.monotonic() + 60
        while not urls and time.monotonic() < deadline:
            time.sleep(0.05)
        assert urls, "watch never served its page"
        yield urls[0], result, swarm
    finally:
        while "loop" not in box and observer.is_alive():
            time.sleep(0.05)
        if "loop" in box:
            box["loop"].call_soon_threadsafe(box["stop"].set)
        observer.join(30)
        swarm.join(120)
    assert not observer.is_alive() and not swarm.is_alive()
    assert ListeningOnly.sent == [], "the watcher sent something"
    assert result["run"].summary["messages_rejected"] == 0


def links_within(positions: list, radius: float) -> list[list[int]]:
    return [
        [i, j] for i in range(len(positions)) for j in range(i + 1, len(positions))
        if np.hypot(*np.subtract(positions[i], positions[j])) <= radius
    ]


def test_the_stream_is_the_run_step_by_step_with_beliefs_only_at_samples(scenario, monkeypatch, tmp_path):
    """Metric points at metric samples (every 0.5 s), the kept robots' beliefs at belief samples
    (every 1 s), each those of the launcher's replay.npz, rows in belief_robots order."""
    n_steps, sample_every = schedule(scenario)
    with live_swarm(scenario, monkeypatch) as (url, result, swarm):
        host, port = url.split("//")[1].rstrip("/").split(":")
        page = http.client.HTTPConnection(host, int(port), timeout=10)
        page.request("GET", "/")
        text = page.getresponse().read().decode()
        page.close()
        assert 'new EventSource("events")' in text
        assert not re.search(r"https?://", text, re.I) and not re.search(r"<script[^>]*\bsrc\s*=", text, re.I)
        assert all(f'id="toggle-{name}"' in text for name in TOGGLES) and 'id="belief"' in text

        events = http.client.HTTPConnection(host, int(port), timeout=30)
        events.request("GET", "/events")
        stream = events.getresponse()
        messages = []
        while not messages or messages[-1]["kind"] != "done":
            line = stream.readline().decode()
            if line.startswith("data: "):
                messages.append(json.loads(line[6:]))
                messages[-1]["bytes"] = len(line)
        events.close()
    history, steps = messages[0], [m for m in messages if m["kind"] == "step"]
    assert history["kind"] == "history" and history["run"].startswith(scenario.scenario.name + "-")
    frames = len(history["t"]) + len(steps)
    assert frames == n_steps + 1, "a step is missing"
    assert [m["f"] for m in steps] == list(range(len(history["t"]), frames))
    assert [m["t"] for m in steps] == sorted(m["t"] for m in steps)

    # positions: where the launcher recorded them, at every step
    trajectories = result["run"].trajectories
    for m in steps:
        assert len(m["p"]) == 2 * scenario.robots.count
        np.testing.assert_allclose(np.reshape(m["p"], (-1, 2)), trajectories[m["step"] + 1], atol=1e-3)
    assert np.abs(np.subtract(steps[-1]["p"], steps[0]["p"])).max() > 1.0, "the robots did not move"

    # plans at record frames, metric points at metric samples, beliefs at belief samples only,
    # and compact steps
    for m in steps:
        done = m["step"] + 1
        assert ("plans" in m) == (done % record_every(scenario) == 0)
        assert ("sample" in m) == (done % sample_every == 0 or done == n_steps)
        assert ("belief" in m) == (done % beliefs_every(scenario) == 0 or done == n_steps)
        if "sample" not in m and "belief" not in m and "plans" not in m:
            assert m["bytes"] < 200
    sampled = [m for m in steps if "sample" in m]
    believed = [m for m in steps if "belief" in m]
    assert believed and believed[-1]["t"] == 3.0

    # the kept robots' beliefs (0 and 3, in that order): the launcher's replay.npz has the same
    result["run"].write(tmp_path)
    with np.load(tmp_path / "replay.npz") as replay:
        assert replay["belief_robots"].tolist() == [0, 3]
        kept_times, kept_psi, kept_visited = replay["belief_time_s"].tolist(), replay["psi_uint8"], replay["visited"]
    for m in believed:
        belief = m["belief"]
        assert belief["t"] == m["t"] and belief["robots"] == [0, 3]
        at = kept_times.index(m["t"])
        psi, visited = unpack(belief["psi"], "u1").reshape(2, 36), unpack(belief["visited"], "u1").reshape(2, 36)
        np.testing.assert_array_equal(psi, kept_psi[at])
        np.testing.assert_array_equal(visited, kept_visited[at].astype(np.uint8))
    assert len(set(psi.ravel().tolist())) > 5 and set(visited.ravel().tolist()) == {0, 1}
    assert not np.array_equal(psi[0], psi[1]), "the two kept robots' beliefs are the same row"

    # coverage and RMS_psi: the launcher's own numbers
    points = history["series"]["time_s"] + [m["sample"]["time_s"] for m in sampled]
    coverage = history["series"]["coverage"] + [m["sample"]["coverage"] for m in sampled]
    rms = history["series"]["rms"] + [m["sample"]["rms"] for m in sampled]
    expected = result["run"].timeseries
    assert points == [s.time_s for s in expected]
    np.testing.assert_allclose(coverage, [s.coverage for s in expected], atol=1e-6)
    np.testing.assert_allclose(rms, [s.rms for s in expected], atol=1e-6)


def test_the_feed_samples_from_the_figures_and_sends_the_kept_robots_beliefs_by_row(tiny_scenario):
    """Six robots on two hosts (0-2, 3-5), 36 cells; the replay keeps robots 0 and 5
    (run.replay_robots = 2). Step 0's figures: visited cells 36, 18, 0, 9, 9, 0, so coverage
    = 72 / (6 * 36) = 1/3; squared errors 0.04, 0.09, 0.16, 0.01, 0.25, 0.36, so RMS = mean of
    0.2 .. 0.6 = 2.1 / 6 = 0.35; robots 0 and 4 know a source cell: found 2/6. Its belief: row 0
    is robot 0's (host 0: levels 7, first 18 cells visited), row 1 robot 5's (host 1: levels 200,
    cells 0 and 35 visited), visited unpacked to a byte a cell. At step 1 host 1 sends figures
    but no beliefs: robot 5's row is psi 255, nothing visited. Step 2 carries figures only: a
    sample, no belief; step 3 neither. The page names the kept robots in its meta."""
    scenario = tiny_scenario(**{"robots.count": 6, "run.replay_robots": 2, "run.duration_s": 0.4})
    cells = 36
    assert replay_robot_ids(scenario).tolist() == [0, 5] and World(scenario).truth.size == cells
    feed = Feed(scenario, "feed-test", np.ones(cells))
    listener = feed.listen()
    assert json.loads(listener.get_nowait())["belief"] is None
    visited_cells = np.array([36, 18, 0, 9, 9, 0])
    squared_error = np.array([0.04, 0.09, 0.16, 0.01, 0.25, 0.36])
    knows = np.array([1, 0, 0, 0, 1, 0], dtype=bool)
    seen_0 = np.zeros((1, cells), dtype=bool)
    seen_0[0, :18] = True
    seen_5 = np.zeros((1, cells), dtype=bool)
    seen_5[0, [0, 35]] = True

    def report(host, step, beliefs, figures=True):
        robots = np.arange(3 * host, 3 * host + 3)
        record = {"host": host, "step": step, "robots": robots, "positions": np.full((3, 2), 10.0 + step)}
        if figures:
            part = slice(3 * host, 3 * host + 3)
            seen = np.zeros((3, cells), dtype=bool)
            record.update(figure_fields(BeliefFigures(robots, visited_cells[part], squared_error[part], knows[part], seen.any(axis=0))))
        if beliefs:
            kept, level, seen = (0, 7, seen_0) if host == 0 else (5, 200, seen_5)
            record.update({"belief_robots": np.array([kept]), "psi_levels": np.full((1, cells), level, dtype=np.uint8),
                           "visited_bits": np.packbits(seen, axis=-1)})
        return step_record(record, 6, cells)

    for step, beliefs_of, figures in ((0, (0, 1), True), (1, (0,), True), (2, (), True), (3, (), False)):
        for host in (0, 1):
            feed.add(report(host, step, host in beliefs_of, figures))
    messages = [json.loads(listener.get_nowait()) for _ in range(4)]
    assert [m["step"] for m in messages] == [0, 1, 2, 3]
    first, second, third, fourth = messages
    assert first["sample"]["coverage"] == pytest.approx(1 / 3, abs=1e-6)
    assert first["sample"]["rms"] == pytest.approx(0.35, abs=1e-6)
    assert first["sample"]["found_fraction"] == pytest.approx(2 / 6, abs=1e-6)
    assert first["belief"]["robots"] == [0, 5] and first["belief"]["t"] == pytest.approx(0.1)
    psi = unpack(first["belief"]["psi"], "u1").reshape(2, cells)
    visited = unpack(first["belief"]["visited"], "u1").reshape(2, cells)
    np.testing.assert_array_equal(psi, [[7] * cells, [200] * cells])
    np.testing.assert_array_equal(visited, np.concatenate([seen_0, seen_5]).astype(np.uint8))
    psi = unpack(second["belief"]["psi"], "u1").reshape(2, cells)
    visited = unpack(second["belief"]["visited"], "u1").reshape(2, cells)
    np.testing.assert_array_equal(psi, [[7] * cells, [255] * cells])
    np.testing.assert_array_equal(visited, np.concatenate([seen_0, np.zeros((1, cells), bool)]).astype(np.uint8))
    assert "sample" in second and "sample" in third and "belief" not in third
    assert "sample" not in fourth and "belief" not in fourth
    assert feed.series["coverage"] == [pytest.approx(1 / 3, abs=1e-6)] * 3

    live = embedded_html(page(scenario, feed, World(scenario).image))
    assert live["meta"]["belief_robots"] == [0, 5] and live["meta"]["n_robots"] == 6


def embedded_html(text: str) -> dict:
    match = re.search(r'<script type="application/json" id="gbpswarm-data">(.*?)</script>', text, re.S)
    assert match, "the data block is missing"
    return json.loads(match.group(1))


def map_checksum(chromium) -> list[int]:
    """[sum of the pixel bytes, number of distinct colours] of the live map's world area."""
    return chromium.evaluate("""(() => {
        const c = document.getElementById('map'), g = gbpswarmWatch.geometry();
        const side = Math.floor(g.size_m * g.scale);
        const d = c.getContext('2d').getImageData(g.pad + 1, g.pad + 1, side - 2, side - 2).data;
        let sum = 0; const colours = new Set();
        for (let i = 0; i < d.length; i += 4) { sum += d[i] + d[i + 1] + d[i + 2]; colours.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]); }
        return [sum, colours.size];
    })()""")


def canvas_colours(chromium, canvas_id: str) -> dict:
    """{"#rrggbb": count} of the given colours' pixels (within 40 per channel) on a canvas."""
    return chromium.evaluate(f"""(() => {{
        const c = document.getElementById('{canvas_id}'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const want = {{ '#2563eb': [37, 99, 235], '#dc2626': [220, 38, 38] }}, out = {{}};
        let colours = new Set();
        for (let i = 0; i < d.length; i += 4) {{
            colours.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
            for (const [name, [r, g, b]] of Object.entries(want))
                if (Math.abs(d[i] - r) < 40 && Math.abs(d[i + 1] - g) < 40 && Math.abs(d[i + 2] - b) < 40) out[name] = (out[name] || 0) + 1;
        }}
        out.colours = colours.size;
        return out;
    }})()""")


@needs_chromium
def test_the_live_page_shows_what_the_replay_shows_as_the_swarm_runs(browser, scenario, monkeypatch):
    hook = "gbpswarmWatch"
    r_c = scenario.radio.comm_radius_m
    with live_swarm(scenario, monkeypatch) as (url, result, swarm):
        browser.call("Page.navigate", url=url)
        ready = browser.wait_for("document.readyState === 'complete' && document.body.dataset.ready !== '0' && document.body.dataset.ready")
        assert ready == "1", browser.evaluate("document.getElementById('error').textContent")
        geometry = browser.evaluate(f"{hook}.geometry()")

        # the robots advance while the run goes, drawn where they are, linked within r_C
        seen, links_seen = [], 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            state = browser.evaluate(f"({{frame: {hook}.frame, links: {hook}.links, done: {hook}.done}})")
            if state["frame"] is not None and (not seen or state["frame"]["index"] != seen[-1]["frame"]["index"]):
                seen.append(state)
                positions = state["frame"]["positions"]
                assert state["links"] == links_within(positions, r_c), state
                links_seen += len(state["links"])
            if state["done"]:
                break
            time.sleep(0.1)
        live = [s for s in seen if not s["done"]]
        assert len(live) >= 2, f"saw {len(live)} distinct frames while the run went"
        assert live[-1]["frame"]["t"] > live[0]["frame"]["t"]
        assert np.abs(np.subtract(live[-1]["frame"]["positions"], live[0]["frame"]["positions"])).max() > 0.1, "no robot moved"
        assert links_seen > 0
        swarm.join(120)
        assert browser.wait_for(f"{hook}.done && {hook}.frames === {schedule(scenario)[0] + 1}", timeout=20)

        # the last frame: the launcher's final positions, drawn there
        final = browser.evaluate(f"{hook}.frame")
        np.testing.assert_allclose(final["positions"], result["run"].trajectories[-1], atol=1e-3)
        for i, (x, y) in enumerate(final["positions"]):
            got = browser.evaluate(f"{hook}.robotPixel({i})")
            expected = [geometry["pad"] + x * geometry["scale"], geometry["pad"] + (geometry["size_m"] - y) * geometry["scale"]]
            assert np.hypot(*np.subtract(got, expected)) <= 1.5
            r, g, b, a = browser.evaluate(
                f"Array.from(document.getElementById('map').getContext('2d').getImageData({int(got[0])}, {int(got[1])}, 1, 1).data)"
            )
            assert a == 255 and max(r, g, b) - min(r, g, b) > 60, f"robot {i} is not drawn at {got}: {r, g, b}"
        assert browser.evaluate(f"{hook}.links") == links_within(final["positions"], r_c) != []

        # every toggle changes the map, and back
        assert browser.evaluate(f"{hook}.toggles") == {
            "paths": True, "plans": True, "goals": True, "links": True, "comm": False, "sensor": True,
        }
        before = map_checksum(browser)
        for name in TOGGLES:
            on = browser.evaluate(f"{hook}.toggles.{name}")
            browser.evaluate(f"document.getElementById('toggle-{name}').click()")
            assert browser.evaluate(f"{hook}.toggles.{name}") is (not on)
            assert map_checksum(browser) != before, f"toggling {name} changed nothing"
            browser.evaluate(f"document.getElementById('toggle-{name}').click()")
            assert map_checksum(browser) == before

        # a kept robot's belief at the latest sample, beside the truth; a note for one not kept
        assert browser.evaluate(f"{hook}.samples") == len(result["run"].timeseries)
        assert browser.evaluate(f"{hook}.belief_time") == pytest.approx(scenario.run.duration_s)
        assert browser.evaluate(f"{hook}.belief_robots") == [0, 3]
        assert browser.evaluate(
            "Array.from(document.getElementById('belief').options).filter((o) => !o.disabled).map((o) => o.value)"
        ) == ["truth", "0", "3"]
        truth = canvas_colours(browser, "belief-map")
        browser.evaluate("(() => { const s = document.getElementById('belief'); s.value = '3'; s.dispatchEvent(new Event('change')); })()")
        assert browser.evaluate(f"{hook}.belief") == 3 and browser.evaluate(f"{hook}.belief_kept") is True
        assert browser.evaluate("document.getElementById('belief-map').dataset.belief") == "3"
        assert int(browser.evaluate("document.getElementById('belief-map').dataset.sample")) >= 0
        assert "Robot 3" in browser.evaluate("document.getElementById('belief-title').textContent")
        belief = canvas_colours(browser, "belief-map")
        assert belief != truth and belief["colours"] > 20, "the belief canvas is blank or shows the truth"
        browser.evaluate(f"{hook}.selectBelief(1)")
        assert browser.evaluate(f"{hook}.belief") == 1 and browser.evaluate(f"{hook}.belief_kept") is False
        assert browser.evaluate("document.getElementById('belief-map').dataset.kept") == "0"
        assert "Robot 1's belief is not kept: the replay keeps the beliefs of 2 robots (run.replay_robots)" in browser.evaluate(
            "document.getElementById('belief-legend').textContent"
        )
        assert canvas_colours(browser, "belief-map") != belief, "robot 1 shows robot 3's map"

        # the curves: the launcher's coverage and RMS, drawn
        series = browser.evaluate(f"{hook}.series()")
        expected = result["run"].timeseries
        assert series["time_s"] == [s.time_s for s in expected]
        np.testing.assert_allclose(series["coverage"], [s.coverage for s in expected], atol=1e-6)
        np.testing.assert_allclose(series["rms"], [s.rms for s in expected], atol=1e-6)
        curves = canvas_colours(browser, "curves")
        assert curves.get("#2563eb", 0) > 100 and curves.get("#dc2626", 0) > 100, curves

        # nothing but the page and its event stream came over the network (and the favicon the
        # browser asks any http page for), and no errors
        urls = requests_made(browser)
        assert url in urls and url + "events" in urls
        assert all(u in (url, url + "events", url + "favicon.ico") or u.startswith(("data:", "blob:")) for u in urls), urls
        assert page_errors(browser) == []


def test_a_taken_port_is_said_at_once_with_exit_2(capsys):
    """Before the swarm is even looked for (no router is at the endpoint)."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["watch", "--connect", "tcp/127.0.0.1:9", "--port", str(port)]) == 2
    error = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in error and "--port" in error
