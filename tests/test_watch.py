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

import sim.watch
from sim.cli import main
from sim.host import record_every, schedule
from sim.launch import run_distributed
from sim.watch import watch
from transport.zenoh import ZenohTransport

from conftest import free_endpoint
from test_replay import browser, needs_chromium, page_errors, requests_made, unpack  # noqa: F401 (browser: a fixture)

TOGGLES = ("paths", "plans", "goals", "links", "comm", "sensor")


@pytest.fixture
def scenario(tiny_scenario):
    """Four robots over two host processes for 3 simulated seconds, a metric sample every 0.5 s;
    they start with three pairs within r_C = 30 m and three beyond it."""
    return tiny_scenario(**{"run.duration_s": 3.0, "run.metrics_period_s": 0.5})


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
    monkeypatch.setattr(sim.watch, "ZenohTransport", ListeningOnly)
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


def test_the_stream_is_the_run_step_by_step_with_beliefs_only_at_samples(scenario, monkeypatch):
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

    # plans at record frames, beliefs and metric points at samples only, and compact steps
    for m in steps:
        done = m["step"] + 1
        assert ("plans" in m) == (done % record_every(scenario) == 0)
        assert ("belief" in m) == ("sample" in m) == (done % sample_every == 0 or done == n_steps)
        if "belief" not in m and "plans" not in m:
            assert m["bytes"] < 200
    sampled = [m for m in steps if "belief" in m]
    psi = unpack(sampled[-1]["belief"]["psi"], "u1")
    assert psi.size == scenario.robots.count * 36 and len(set(psi.tolist())) > 5
    assert set(unpack(sampled[-1]["belief"]["visited"], "u1").tolist()) <= {0, 1}

    # coverage and RMS_psi: the launcher's own numbers
    points = history["series"]["time_s"] + [m["sample"]["time_s"] for m in sampled]
    coverage = history["series"]["coverage"] + [m["sample"]["coverage"] for m in sampled]
    rms = history["series"]["rms"] + [m["sample"]["rms"] for m in sampled]
    expected = result["run"].timeseries
    assert points == [s.time_s for s in expected]
    np.testing.assert_allclose(coverage, [s.coverage for s in expected], atol=1e-6)
    np.testing.assert_allclose(rms, [s.rms for s in expected], atol=1e-6)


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

        # a robot's belief at the latest sample, beside the truth
        assert browser.evaluate(f"{hook}.samples") == len(result["run"].timeseries)
        assert browser.evaluate(f"{hook}.belief_time") == pytest.approx(scenario.run.duration_s)
        truth = canvas_colours(browser, "belief-map")
        browser.evaluate("(() => { const s = document.getElementById('belief'); s.value = '1'; s.dispatchEvent(new Event('change')); })()")
        assert browser.evaluate(f"{hook}.belief") == 1
        assert browser.evaluate("document.getElementById('belief-map').dataset.belief") == "1"
        assert int(browser.evaluate("document.getElementById('belief-map').dataset.sample")) >= 0
        assert "Robot 1" in browser.evaluate("document.getElementById('belief-title').textContent")
        belief = canvas_colours(browser, "belief-map")
        assert belief != truth and belief["colours"] > 20, "the belief canvas is blank or shows the truth"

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
