"""`watch` follows a live multi-process swarm as a read-only observer."""

from __future__ import annotations

import asyncio
import http.client
import json
import threading
import time

from sim.launch import run_distributed
from sim.watch import watch

from conftest import free_endpoint


def test_watch_shows_a_live_swarms_robots_advancing(tiny_scenario):
    scenario = tiny_scenario(**{"run.duration_s": 30.0})
    endpoint = free_endpoint()
    result = {}
    swarm = threading.Thread(target=lambda: result.setdefault("run", run_distributed(scenario, 2, listen=endpoint)))
    swarm.start()
    urls, loop_box = [], {}

    def observe():
        async def main():
            loop_box["stop"] = asyncio.Event()
            loop_box["loop"] = asyncio.get_running_loop()
            while True:
                try:
                    await watch(endpoint, 0, ready=urls.append, stop=loop_box["stop"])
                    return
                except Exception:  # the hub may not be up yet
                    if loop_box["stop"].is_set():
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
        host, port = urls[0].split("//")[1].rstrip("/").split(":")
        page = http.client.HTTPConnection(host, int(port), timeout=10)
        page.request("GET", "/")
        assert "EventSource" in page.getresponse().read().decode()
        events = http.client.HTTPConnection(host, int(port), timeout=20)
        events.request("GET", "/events")
        stream = events.getresponse()
        frames = []
        while len(frames) < 5:
            line = stream.readline().decode().strip()
            if line.startswith("data: "):
                frames.append(json.loads(line[6:]))
        events.close()
        times = [f["t"] for f in frames]
        assert times == sorted(times) and times[-1] > times[0]
        assert len(frames[0]["robots"]) == 4
        assert frames[-1]["robots"] != frames[0]["robots"], "the robots did not move"
    finally:
        if "loop" in loop_box:
            loop_box["loop"].call_soon_threadsafe(loop_box["stop"].set)
        observer.join(30)
        swarm.join(120)
    assert result["run"].summary["messages_rejected"] == 0
