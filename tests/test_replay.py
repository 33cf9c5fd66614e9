"""The replay page: self-contained, small, and right when a real headless Chromium plays it.

The browser tests drive Debian's chromium (/usr/bin/chromium, or $GBPSWARM_CHROMIUM) over the
Chrome DevTools Protocol with a minimal websocket client of the standard library's; they are
skipped, with the reason, only when no chromium is installed and CI is not set (in CI they fail).
"""

from __future__ import annotations

import base64
import gzip
import http.client
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.run.settings import replay_robot_ids
from sim.view.replay import BELIEF_VALUES_MAX, MAX_FRAMES, ReplayError, pack_replay, write_replay
from sim.run.runner import run_scenario
from sim.scenario import load_scenario, with_overrides

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = os.environ.get("GBPSWARM_CHROMIUM", "/usr/bin/chromium")


# --- fixtures ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A real 3-robot, 4 s run written by the runner, with its replay page."""
    scenario = with_overrides(load_scenario(ROOT / "scenarios/demo.toml"), {
        "robots.count": 3, "run.duration_s": 4.0, "world.size_m": 60.0, "radio.comm_radius_m": 40.0,
        "scenario.seed": 3,
    })
    out = tmp_path_factory.mktemp("run")
    run_scenario(scenario).write(out)
    write_replay(out)
    return out


@pytest.fixture(scope="module")
def kept_run_dir(tmp_path_factory):
    """A real 6-robot, 3 s run that keeps the beliefs of 2 robots (run.replay_robots), with its
    replay page: the kept robots are 0 and 5 (2 spread over ids 0..5, the first and the last)."""
    scenario = with_overrides(load_scenario(ROOT / "scenarios/demo.toml"), {
        "robots.count": 6, "run.replay_robots": 2, "run.duration_s": 3.0, "world.size_m": 60.0,
        "radio.comm_radius_m": 40.0, "scenario.seed": 3,
    })
    assert replay_robot_ids(scenario).tolist() == [0, 5]
    out = tmp_path_factory.mktemp("kept")
    run_scenario(scenario).write(out)
    write_replay(out)
    return out


@pytest.fixture(scope="module")
def pso_like_dir(run_dir, tmp_path_factory):
    """The same run without replay.npz, as a hybrid-pso run leaves it."""
    out = tmp_path_factory.mktemp("pso")
    for name in ("summary.json", "trajectories.csv", "timeseries.csv", "field.npy"):
        shutil.copy(run_dir / name, out / name)
    write_replay(out)
    return out


def trajectories(directory: Path) -> dict[float, np.ndarray]:
    table = np.loadtxt(directory / "trajectories.csv", delimiter=",", skiprows=1)
    out: dict[float, np.ndarray] = {}
    for t in np.unique(table[:, 0]):
        rows = table[table[:, 0] == t]
        out[round(float(t), 6)] = rows[np.argsort(rows[:, 1]), 2:4]
    return out


def embedded(page: Path) -> dict:
    text = page.read_text(encoding="utf-8")
    match = re.search(r'<script type="application/json" id="gbpswarm-data">(.*?)</script>', text, re.S)
    assert match, "the data block is missing"
    return json.loads(match.group(1))


def unpack(b64: str, dtype: str) -> np.ndarray:
    return np.frombuffer(gzip.decompress(base64.b64decode(b64)), dtype=dtype)


def undelta(values: np.ndarray, samples: int) -> np.ndarray:
    """The page's beliefs back from their delta coding in time: (samples, ...) uint8."""
    return np.cumsum(values.reshape(samples, -1).astype(np.int64), axis=0).astype(np.uint8)


def hand_made_run(directory: Path, n_robots: int, levels: np.ndarray, kept: list[int] | None) -> Path:
    """A 2 s run directory of `n_robots` robots standing still in a row near the bottom-left
    corner of a 100 m world of 10 x 10 cells, with beliefs at 0 s and 1 s: psi_uint8[s, row] is
    levels[s, row] at every cell, every cell visited. With `kept`, replay.npz names the robots
    of its rows (belief_robots); without it, it is a replay.npz of before robots were kept,
    whose rows are every robot's."""
    directory.mkdir(parents=True, exist_ok=True)
    summary = {"scenario": {"world": {"size_m": 100.0, "cell_m": 10.0, "sensor_radius_m": 10.0},
                            "radio": {"comm_radius_m": 20.0}, "robots": {"count": n_robots, "radius_m": 1.0},
                            "run": {"dt_s": 0.1}, "scenario": {"name": "hand-made"}}}
    (directory / "summary.json").write_text(json.dumps(summary))
    rows = [f"{step / 10:.1f},{i},{5.0 + 4.0 * i:.1f},5.0" for step in range(21) for i in range(n_robots)]
    (directory / "trajectories.csv").write_text("time_s,robot,x_m,y_m\n" + "\n".join(rows) + "\n")
    samples, count = levels.shape
    psi = np.repeat(levels.astype(np.uint8)[:, :, None], 100, axis=2)
    fields = {"belief_time_s": np.arange(samples, dtype=float), "psi_uint8": psi, "visited": np.ones(psi.shape, dtype=bool)}
    if kept is not None:
        fields["belief_robots"] = np.array(kept, dtype=np.int64)
    np.savez(directory / "replay.npz", **fields)
    write_replay(directory)
    return directory


# --- without a browser -------------------------------------------------------------------------


def test_the_page_is_one_self_contained_file_holding_the_run(run_dir):
    page = run_dir / "replay.html"
    text = page.read_text(encoding="utf-8")
    assert not re.search(r"https?://", text, re.I)
    assert not re.search(r"<script[^>]*\bsrc\s*=", text, re.I)
    assert not re.search(r"<link[^>]*\bhref\s*=", text, re.I)
    assert not re.search(r"<(img|iframe|object|embed)\b", text, re.I)
    assert "@import" not in text and "url(" not in text and "fetch(" not in text
    assert 20_000 < page.stat().st_size < 1_000_000
    data = embedded(page)
    meta = data["meta"]
    assert meta["n_robots"] == 3 and meta["size_m"] == 60.0 and meta["side"] == 6 and meta["duration_s"] == 4.0
    times = unpack(data["frames"]["times"], "<f8")
    pos = unpack(data["frames"]["pos"], "<f4").reshape(len(times), 3, 2)
    truth = trajectories(run_dir)
    assert len(times) == len(truth) == 41
    for k, t in enumerate(times):
        np.testing.assert_allclose(pos[k], truth[round(float(t), 6)], atol=1e-4)
    assert data["field"]["width"] == data["field"]["height"] == 500
    replay = data["replay"]
    assert replay["horizon"] > 1 and replay["plan_times"] and replay["belief_times"]
    assert meta["belief_robots"] == replay["belief_robots"] == [0, 1, 2], "3 robots, up to 50 kept: all of them"
    assert len(data["series"]["coverage"]) == 5


def test_the_replay_holds_the_beliefs_of_the_robots_the_run_keeps_only(kept_run_dir):
    """6 robots, run.replay_robots = 2: replay.npz has robots 0 and 5's beliefs, (samples, 2,
    36 cells), and the page embeds those rows, named by meta.belief_robots, as replay.npz has
    them (a belief every run.replay_beliefs_period_s = 1 s: 0, 1, 2, 3 s)."""
    with np.load(kept_run_dir / "replay.npz") as replay:
        assert replay["belief_robots"].tolist() == [0, 5]
        psi, visited, times = replay["psi_uint8"], replay["visited"], replay["belief_time_s"]
    assert psi.shape == visited.shape == (4, 2, 36) and times.tolist() == [0.0, 1.0, 2.0, 3.0]
    assert visited[-1].any(axis=1).all(), "a kept robot has visited nothing by the end"
    data = embedded(kept_run_dir / "replay.html")
    replay = data["replay"]
    assert data["meta"]["n_robots"] == 6 and data["meta"]["belief_robots"] == replay["belief_robots"] == [0, 5]
    assert unpack(replay["belief_times"], "<f8").tolist() == times.tolist()
    np.testing.assert_array_equal(undelta(unpack(replay["psi"], "u1"), 4), psi.reshape(4, -1))
    np.testing.assert_array_equal(undelta(unpack(replay["visited"], "u1"), 4), visited.reshape(4, -1))


def test_pack_replay_budgets_and_checks_the_beliefs_by_the_kept_robots():
    """1000 robots of which 2 are kept, 100 cells, 1001 samples: 2 * 100 * 1001 = 200 200
    robot-cells, within BELIEF_VALUES_MAX (10^7), so every sample stays (counting 1000 robots,
    10^7 // (1000 * 100) = 100 would). Beliefs whose rows are not the kept robots' (1000 rows
    for 2 ids), or ids that are not distinct ascending ids of the run's robots, are left out."""
    assert BELIEF_VALUES_MAX == 10_000_000
    samples, cells = 1001, 100
    psi = np.zeros((samples, 2, cells), dtype=np.uint8)
    replay = {"belief_time_s": np.arange(samples, dtype=float), "psi_uint8": psi, "visited": psi > 0,
              "belief_robots": np.array([0, 999])}
    packed = pack_replay(replay, 100.0, cells, 1000)
    assert packed["belief_robots"] == [0, 999] and len(unpack(packed["belief_times"], "<f8")) == samples
    assert len(unpack(packed["psi"], "u1")) == samples * 2 * cells
    every_robot = dict(replay, psi_uint8=np.zeros((2, 1000, cells), np.uint8), visited=np.zeros((2, 1000, cells), bool),
                       belief_time_s=np.arange(2.0))
    assert pack_replay(every_robot, 100.0, cells, 1000) is None
    for ids in ([999, 0], [0, 1000], [-1, 5], [3, 3]):
        assert pack_replay(dict(replay, belief_robots=np.array(ids)), 100.0, cells, 1000) is None, ids
    old = {key: value for key, value in every_robot.items() if key != "belief_robots"}
    assert pack_replay(old, 100.0, cells, 1000)["belief_robots"] == list(range(1000))
    none_kept = dict(replay, belief_robots=np.zeros(0, np.int64), psi_uint8=np.array([]), visited=np.array([]),
                     plans=np.zeros((1, 1000, 3, 2)), goals=np.zeros((1, 1000, 2)), frame_time_s=np.zeros(1))
    packed = pack_replay(none_kept, 100.0, cells, 1000)
    assert packed["belief_robots"] == [] and packed["belief_times"] is None and packed["plan_times"]


def test_a_run_without_replay_npz_still_gets_a_page(pso_like_dir):
    data = embedded(pso_like_dir / "replay.html")
    assert data["replay"] is None and data["meta"]["n_robots"] == 3


def test_a_long_run_stays_a_few_megabytes_with_exact_positions_at_its_frames(tmp_path):
    """1000 s, 20 robots, 400 cells: the size of the paper's exploration runs."""
    rng = np.random.default_rng(0)
    n, steps, dt, size, side = 20, 10_001, 0.1, 200.0, 20
    velocity = rng.normal(0, 1, (steps, n, 2)).cumsum(axis=0) * 0.05
    positions = np.clip(rng.uniform(20, 180, (1, n, 2)) + velocity.cumsum(axis=0) * dt, 0, size)
    summary = {"scenario": {"world": {"size_m": size, "cell_m": 10.0, "sensor_radius_m": 10.0},
                            "radio": {"comm_radius_m": 30.0}, "robots": {"count": n, "radius_m": 1.0},
                            "run": {"dt_s": dt}, "scenario": {"name": "long"}}}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    rows = np.column_stack([
        np.repeat(np.round(np.arange(steps) * dt, 10), n), np.tile(np.arange(n), steps), positions.reshape(-1, 2),
    ])
    (tmp_path / "trajectories.csv").write_text(
        "time_s,robot,x_m,y_m\n" + ("%.1f,%d,%.6f,%.6f\n" * len(rows)) % tuple(rows.ravel())
    )
    samples = np.arange(0, 1001)
    (tmp_path / "timeseries.csv").write_text(
        "time_s,coverage,rms,found_fraction,rms_bound\n"
        + "".join(f"{t}.0,{min(1, t / 800)},{0.7 * np.exp(-t / 300)},0.0,\n" for t in samples)
    )
    np.save(tmp_path / "field.npy", rng.uniform(0, 1, (500, 500)).astype(np.float32))
    frames = np.arange(0, steps, 5)
    offsets = np.linspace(0, 5, 8)[None, None, :, None]
    plans = (positions[frames][:, :, None, :] + offsets * np.sign(velocity[frames])[:, :, None, :]).astype(np.float32)
    visited = np.cumsum(rng.uniform(size=(len(samples), n, side * side)) < 0.004, axis=0) > 0
    psi = np.where(visited, np.round(rng.uniform(0, 255, (1, n, side * side))), 255).astype(np.uint8)
    np.savez(
        tmp_path / "replay.npz", frame_time_s=frames * dt, plans=plans, goals=plans[:, :, -1],
        belief_time_s=samples * 1.0, psi_uint8=psi, visited=visited,
    )
    page = write_replay(tmp_path)
    print(f"long run replay.html: {page.stat().st_size / 1e6:.2f} MB")
    assert page.stat().st_size < 4_000_000
    data = embedded(page)
    times = unpack(data["frames"]["times"], "<f8")
    assert len(times) <= MAX_FRAMES and times[0] == 0.0 and times[-1] == 1000.0
    pos = unpack(data["frames"]["pos"], "<f4").reshape(len(times), n, 2)
    steps_kept = np.round(times / dt).astype(int)
    np.testing.assert_allclose(pos, positions[steps_kept], atol=1e-4)
    assert len(unpack(data["replay"]["belief_times"], "<f8")) == 1001


def test_not_a_run_directory(tmp_path):
    with pytest.raises(ReplayError, match="summary.json is missing: .* holds no run; make one with `gbpswarm run SCENARIO --out"):
        write_replay(tmp_path)


@pytest.mark.parametrize("name", ["summary.json", "trajectories.csv", "replay.npz", "field.npy"])
def test_a_truncated_run_file_is_a_message_and_exit_2(run_dir, tmp_path, capsys, name):
    """(A cut timeseries.csv is shown as far as it goes: a missing value is a gap in a curve.)"""
    for other in ("summary.json", "trajectories.csv", "timeseries.csv", "replay.npz", "field.npy"):
        shutil.copy(run_dir / other, tmp_path / other)
    whole = (tmp_path / name).read_bytes()
    (tmp_path / name).write_bytes(whole[: len(whole) // 2])
    assert main(["replay", str(tmp_path)]) == 2
    error = capsys.readouterr().err
    assert str(tmp_path) in error and "--force" in error and not (tmp_path / "replay.html").exists()


# --- a minimal Chrome DevTools Protocol client -------------------------------------------------


class WebSocket:
    """Just enough of RFC 6455 for CDP: text frames out (masked), text frames in."""

    def __init__(self, url: str, timeout: float):
        parts = urllib.parse.urlsplit(url)
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((
            f"GET {parts.path} HTTP/1.1\r\nHost: {parts.hostname}:{parts.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode())
        self.buffer = b""
        while b"\r\n\r\n" not in self.buffer:
            self.buffer += self._chunk()
        head, self.buffer = self.buffer.split(b"\r\n\r\n", 1)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"websocket handshake refused: {head[:200]!r}")

    def _chunk(self) -> bytes:
        data = self.sock.recv(1 << 20)
        if not data:
            raise ConnectionError("the browser closed the websocket")
        return data

    def _read(self, count: int) -> bytes:
        while len(self.buffer) < count:
            self.buffer += self._chunk()
        data, self.buffer = self.buffer[:count], self.buffer[count:]
        return data

    def _send(self, opcode: int, payload: bytes) -> None:
        length = len(payload)
        if length < 126:
            header = struct.pack("!BB", 0x80 | opcode, 0x80 | length)
        elif length < 1 << 16:
            header = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, length)
        else:
            header = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, length)
        mask = os.urandom(4)
        masked = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), length)).tobytes()
        self.sock.sendall(header + mask + masked)

    def send(self, text: str) -> None:
        self._send(0x1, text.encode())

    def recv(self) -> str:
        message = b""
        while True:
            first, second = self._read(2)
            length = second & 0x7F
            if length == 126:
                (length,) = struct.unpack("!H", self._read(2))
            elif length == 127:
                (length,) = struct.unpack("!Q", self._read(8))
            mask = self._read(4) if second & 0x80 else None
            payload = self._read(length)
            if mask:
                payload = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), length)).tobytes()
            opcode = first & 0x0F
            if opcode == 0x8:
                raise ConnectionError("the browser closed the websocket")
            if opcode == 0x9:
                self._send(0xA, payload)
                continue
            if opcode in (0x0, 0x1, 0x2):
                message += payload
                if first & 0x80:
                    return message.decode()

    def close(self) -> None:
        try:
            self._send(0x8, b"")
        except OSError:
            pass
        self.sock.close()


class Chromium:
    """A headless chromium of its own (own profile dir, own process group), driven over CDP."""

    def __init__(self, timeout: float = 15.0):
        self.profile = tempfile.mkdtemp(prefix="gbpswarm-chromium-")
        self.events: list[dict] = []
        self.next_id = 0
        self.ws = None
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--disable-extensions", "--disable-default-apps", "--no-first-run", "--no-default-browser-check",
             "--mute-audio", "--hide-scrollbars", "--force-device-scale-factor=1", "--window-size=1240,1200",
             f"--user-data-dir={self.profile}", "--remote-debugging-port=0", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        try:
            port = self._devtools_port(timeout)
            self.ws = WebSocket(self._page_socket(port, timeout), timeout)
        except BaseException:
            self.close()
            raise

    def _devtools_port(self, timeout: float) -> int:
        marker = Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with status {self.proc.returncode} before it listened")
            if marker.is_file():
                lines = marker.read_text().split()
                if lines:
                    return int(lines[0])
            time.sleep(0.05)
        raise TimeoutError("chromium did not open its DevTools port")

    def _page_socket(self, port: int, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
            try:
                connection.request("GET", "/json/list")
                targets = json.loads(connection.getresponse().read())
            finally:
                connection.close()
            pages = [t for t in targets if t.get("type") == "page" and "webSocketDebuggerUrl" in t]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
            time.sleep(0.05)
        raise TimeoutError("chromium has no page target")

    def call(self, method: str, **params):
        self.next_id += 1
        ident = self.next_id
        self.ws.send(json.dumps({"id": ident, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == ident:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            if "method" in message:
                self.events.append(message)

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.05)
        raise TimeoutError(f"waited {timeout} s for {expression}")

    def open(self, page: Path) -> str:
        url = page.resolve().as_uri()
        self.call("Page.navigate", url=url)
        state = self.wait_for("document.readyState === 'complete' && document.body.dataset.ready !== '0' && document.body.dataset.ready")
        assert state == "1", self.evaluate("document.getElementById('error').textContent")
        return url

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)  # its renderer and helper processes, if any are left
        except (ProcessLookupError, PermissionError):
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            pass
        shutil.rmtree(self.profile, ignore_errors=True)


HAVE_CHROMIUM = os.access(CHROMIUM, os.X_OK)
# CI installs chromium (.ci/run), so there a missing browser fails the browser tests instead of skipping them.
BROWSER_EXPECTED = os.environ.get("CI", "").lower() not in ("", "0", "false")
needs_chromium = pytest.mark.skipif(
    not HAVE_CHROMIUM and not BROWSER_EXPECTED,
    reason=f"no chromium at {CHROMIUM}: install Debian's `chromium` package (`.ci/run` does) to test the replay page",
)


@pytest.fixture
def browser():
    if not HAVE_CHROMIUM:
        pytest.fail(f"CI is set but there is no chromium at {CHROMIUM}: .ci/run installs Debian's `chromium` package")
    chromium = Chromium()
    try:
        chromium.call("Page.enable")
        chromium.call("Runtime.enable")
        chromium.call("Network.enable")
        yield chromium
    finally:
        chromium.close()


def requests_made(chromium: Chromium) -> list[str]:
    return [e["params"]["request"]["url"] for e in chromium.events if e["method"] == "Network.requestWillBeSent"]


def page_errors(chromium: Chromium) -> list:
    return [
        e["params"] for e in chromium.events
        if e["method"] == "Runtime.exceptionThrown"
        or (e["method"] == "Runtime.consoleAPICalled" and e["params"].get("type") == "error")
    ]


def map_pixel(chromium: Chromium, x: float, y: float) -> list[int]:
    return chromium.evaluate(
        f"Array.from(document.getElementById('map').getContext('2d').getImageData({int(x)}, {int(y)}, 1, 1).data)"
    )


def canvas_checksum(chromium: Chromium, canvas_id: str) -> list[int]:
    """[sum of the pixel bytes, number of distinct colours] of a canvas's world area."""
    return chromium.evaluate(f"""(() => {{
        const c = document.getElementById('{canvas_id}'), g = gbpswarmReplay.geometry();
        const side = Math.floor(g.size_m * g.scale);
        const d = c.getContext('2d').getImageData(g.pad + 1, g.pad + 1, side - 2, side - 2).data;
        let sum = 0; const colours = new Set();
        for (let i = 0; i < d.length; i += 4) {{ sum += d[i] + d[i + 1] + d[i + 2]; colours.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]); }}
        return [sum, colours.size];
    }})()""")


# --- in a real browser -------------------------------------------------------------------------


@needs_chromium
def test_the_page_plays_the_run_in_a_headless_browser(browser, run_dir, pso_like_dir, tmp_path):
    hook = "gbpswarmReplay"
    url = browser.open(run_dir / "replay.html")
    geometry = browser.evaluate(f"{hook}.geometry()")
    assert geometry["dpr"] == 1 and geometry["width"] == geometry["height"]
    state = browser.evaluate(f"{hook}.state()")
    assert state["n_robots"] == 3 and state["duration"] == pytest.approx(4.0) and state["has_replay"]

    # robots where trajectories.csv puts them, at two chosen times, and drawn there
    truth = trajectories(run_dir)
    seen = []
    for t in (1.0, 3.5):
        assert browser.evaluate(f"{hook}.setTime({t})") == pytest.approx(t)
        assert browser.evaluate("document.getElementById('map').dataset.time") == f"{t:.3f}"
        pixels = []
        for i, (x, y) in enumerate(truth[t]):
            expected = [geometry["pad"] + x * geometry["scale"], geometry["pad"] + (geometry["size_m"] - y) * geometry["scale"]]
            got = browser.evaluate(f"{hook}.robotPixel({i})")
            assert np.hypot(*np.subtract(got, expected)) <= 1.5, (t, i, got, expected)
            r, g, b, a = map_pixel(browser, *got)
            assert a == 255 and max(r, g, b) - min(r, g, b) > 60, f"robot {i} is not drawn at {got} at t = {t}: {r, g, b}"
            pixels.append(got)
        seen.append(np.array(pixels))
    assert np.abs(seen[1] - seen[0]).max() > 3, "the robots did not move between the two times"

    # play / pause, speed, slider
    browser.evaluate(f"{hook}.setTime(0)")
    browser.evaluate("(() => { const s = document.getElementById('speed'); s.value = '2'; s.dispatchEvent(new Event('change')); })()")
    assert browser.evaluate(f"{hook}.state().speed") == 2
    browser.evaluate("document.getElementById('play').click()")
    assert browser.evaluate(f"{hook}.state().playing") is True
    deadline = time.monotonic() + 10.0
    while browser.evaluate(f"{hook}.state().time") <= 0.3 and time.monotonic() < deadline:
        time.sleep(0.05)
    playing = browser.evaluate(f"{hook}.state()")
    assert playing["playing"] and 0.3 < playing["time"] < 4.0
    browser.evaluate("document.getElementById('play').click()")
    paused = browser.evaluate(f"{hook}.state()")
    assert not paused["playing"] and paused["time"] >= playing["time"]
    time.sleep(0.2)
    assert browser.evaluate(f"{hook}.state().time") == paused["time"]
    browser.evaluate("(() => { const s = document.getElementById('time'); s.value = '2.5'; s.dispatchEvent(new Event('input')); })()")
    assert browser.evaluate(f"{hook}.state().time") == pytest.approx(2.5)

    # toggles: radio links off and on, and the map changes with them
    assert browser.evaluate(f"{hook}.state().links") > 0
    with_links = canvas_checksum(browser, "map")
    browser.evaluate("document.getElementById('toggle-links').click()")
    assert browser.evaluate(f"{hook}.state().toggles.links") is False
    assert canvas_checksum(browser, "map") != with_links
    browser.evaluate("document.getElementById('toggle-links').click()")
    assert browser.evaluate(f"{hook}.state().toggles") == {
        "paths": True, "plans": True, "goals": True, "links": True, "comm": False, "sensor": True,
    }
    assert canvas_checksum(browser, "map") == with_links

    # one robot's belief beside the truth
    truth_cells = canvas_checksum(browser, "belief-map")
    browser.evaluate("(() => { const s = document.getElementById('belief'); s.value = '1'; s.dispatchEvent(new Event('change')); })()")
    state = browser.evaluate(f"{hook}.state()")
    assert state["belief"] == 1 and state["belief_sample"] >= 0
    assert browser.evaluate("document.getElementById('belief-map').dataset.belief") == "1"
    belief = canvas_checksum(browser, "belief-map")
    assert belief[1] > 20 and belief != truth_cells, "the belief canvas is blank or shows the truth"
    assert "Robot 1" in browser.evaluate("document.getElementById('belief-title').textContent")

    shot = tmp_path / "replay.png"
    shot.write_bytes(base64.b64decode(browser.call("Page.captureScreenshot", format="png")["data"]))
    assert shot.stat().st_size > 10_000

    # a run without replay.npz: plays, with the plan, goal and belief controls disabled
    pso_url = browser.open(pso_like_dir / "replay.html")
    state = browser.evaluate(f"{hook}.state()")
    assert not state["has_replay"] and not state["toggles"]["plans"] and not state["toggles"]["goals"]
    assert browser.evaluate(
        "['toggle-plans', 'toggle-goals', 'belief'].every((id) => document.getElementById(id).disabled)"
    )
    browser.evaluate(f"{hook}.setTime(3.5)")
    got = browser.evaluate(f"{hook}.robotPixel(2)")
    x, y = truth[3.5][2]
    expected = [geometry["pad"] + x * geometry["scale"], geometry["pad"] + (geometry["size_m"] - y) * geometry["scale"]]
    assert np.hypot(*np.subtract(got, expected)) <= 1.5

    # nothing came from the network: only the two pages themselves
    urls = requests_made(browser)
    assert url in urls and pso_url in urls
    assert all(u in (url, pso_url) or u.startswith(("data:", "blob:")) for u in urls), urls
    assert page_errors(browser) == []


def belief_pixel(chromium: Chromium, x_m: float, y_m: float) -> list[int]:
    """[r, g, b, a] of the belief canvas at the world point (x_m, y_m)."""
    x, y = chromium.evaluate(f"gbpswarmReplay.worldToPixel({x_m}, {y_m})")
    return chromium.evaluate(
        f"Array.from(document.getElementById('belief-map').getContext('2d').getImageData({int(x)}, {int(y)}, 1, 1).data)"
    )


def on_robot(chromium: Chromium, kind: str, robot: int) -> None:
    """A mouse event of `kind` on the map at robot `robot`'s centre."""
    chromium.evaluate(f"""(() => {{
        const c = document.getElementById('map'), box = c.getBoundingClientRect(), [x, y] = gbpswarmReplay.robotPixel({robot});
        c.dispatchEvent(new MouseEvent('{kind}', {{ clientX: box.left + x, clientY: box.top + y, bubbles: true }}));
    }})()""")


def belief_panel(chromium: Chromium) -> dict:
    return chromium.evaluate("""(() => {
        const c = document.getElementById('belief-map'), s = document.getElementById('belief');
        return { belief: c.dataset.belief, sample: c.dataset.sample, kept: c.dataset.kept,
                 title: document.getElementById('belief-title').textContent,
                 legend: document.getElementById('belief-legend').textContent,
                 options: Array.from(s.options).filter((o) => !o.disabled).map((o) => o.value), selected: s.value };
    })()""")


@needs_chromium
def test_the_page_shows_a_kept_robots_belief_from_its_row_and_a_note_for_the_others(browser, tmp_path):
    """Five robots of which replay.npz keeps 1 and 4 (rows 0 and 1), psi the same at every cell:
    row 0 (robot 1) 40 then 90, row 1 (robot 4) 200 then 170, at 0 s and 1 s. At 1.5 s robot 4's
    panel is grey 170 (its row of sample 1, undone from its delta 170 - 200 over a stride of
    2 robots' cells, not 5), robot 1's 90, and at 0.5 s robot 4's 200. Robot 2 is not kept: the
    selector does not list it, and picking it (hook, or a click on the map) shows the note, not a
    map. A replay.npz of before robots were kept (no belief_robots, 3 robots' rows 30/90/150 then
    40/100/160) still plays, robot 2's belief from its row 2."""
    hook = "gbpswarmReplay"
    kept = hand_made_run(tmp_path / "kept", 5, np.array([[40, 200], [90, 170]]), [1, 4])
    browser.open(kept / "replay.html")
    assert browser.evaluate(f"{hook}.state().belief_robots") == [1, 4]
    assert belief_panel(browser)["options"] == ["truth", "1", "4"]
    cell = (75.0, 75.0)  # a cell centre far from every robot and its r_S and r_C circles
    for t, robot, grey in ((1.5, 4, 170), (1.5, 1, 90), (0.5, 4, 200), (0.5, 1, 40)):
        browser.evaluate(f"{hook}.setTime({t})")
        browser.evaluate(f"{hook}.selectBelief({robot})")
        state = browser.evaluate(f"{hook}.state()")
        assert state["belief"] == robot and state["belief_kept"] is True and state["belief_sample"] == int(t)
        panel = belief_panel(browser)
        assert panel["kept"] == "1" and panel["sample"] == str(int(t)) and panel["selected"] == str(robot)
        assert f"Robot {robot}'s belief" in panel["title"] and "not kept" not in panel["title"]
        assert belief_pixel(browser, *cell) == [grey, grey, grey, 255], (t, robot)

    note = "Robot 2's belief is not kept: the replay keeps the beliefs of 2 robots (run.replay_robots)"
    browser.evaluate(f"{hook}.setTime(1.5)")
    browser.evaluate(f"{hook}.selectBelief(2)")
    state, panel = browser.evaluate(f"{hook}.state()"), belief_panel(browser)
    assert state["belief"] == 2 and state["belief_kept"] is False
    assert panel["kept"] == "0" and panel["sample"] == "-1" and panel["selected"] == "2"
    assert note in panel["legend"] and "robots 1, 4" in panel["legend"] and "not kept" in panel["title"]
    assert panel["options"] == ["truth", "1", "4"], "a robot not kept became pickable"
    r, g, b, _ = belief_pixel(browser, *cell)
    assert r == g == b and r not in (40, 90, 170, 200), "a robot not kept shows a kept robot's map"

    # the map: the tooltip offers the belief of a kept robot only; a click on any robot picks it
    on_robot(browser, "mousemove", 4)
    assert "click: its belief" in browser.evaluate("document.getElementById('tip').textContent")
    on_robot(browser, "mousemove", 3)
    tip = browser.evaluate("document.getElementById('tip').textContent")
    assert tip.startswith("robot 3 ") and "click: its belief" not in tip and "not kept" in tip
    on_robot(browser, "click", 4)
    assert belief_panel(browser)["kept"] == "1" and belief_pixel(browser, *cell) == [170, 170, 170, 255]
    on_robot(browser, "click", 3)
    panel = belief_panel(browser)
    assert panel["belief"] == "3" and panel["kept"] == "0" and note.replace("Robot 2", "Robot 3") in panel["legend"]
    browser.evaluate(f"{hook}.selectBelief('truth')")
    assert belief_panel(browser)["kept"] == "" and belief_panel(browser)["selected"] == "truth"

    old = hand_made_run(tmp_path / "old", 3, np.array([[30, 90, 150], [40, 100, 160]]), None)
    assert embedded(old / "replay.html")["meta"]["belief_robots"] == [0, 1, 2]
    browser.open(old / "replay.html")
    assert belief_panel(browser)["options"] == ["truth", "0", "1", "2"]
    for t, robot, grey in ((1.5, 2, 160), (0.5, 2, 150), (1.5, 0, 40)):
        browser.evaluate(f"{hook}.setTime({t})")
        browser.evaluate(f"{hook}.selectBelief({robot})")
        assert browser.evaluate(f"{hook}.state().belief_kept") is True
        assert belief_pixel(browser, *cell) == [grey, grey, grey, 255], (t, robot)
    assert page_errors(browser) == []


@needs_chromium
def test_a_run_keeping_two_of_six_robots_shows_their_beliefs_and_a_note_for_the_rest(browser, kept_run_dir):
    """The real 6-robot run with run.replay_robots = 2: robot 5's belief is drawn (a map of many
    colours, titled robot 5's), robot 2's is the note, not a map."""
    hook = "gbpswarmReplay"
    browser.open(kept_run_dir / "replay.html")
    assert browser.evaluate(f"{hook}.state().belief_robots") == [0, 5]
    assert belief_panel(browser)["options"] == ["truth", "0", "5"]
    browser.evaluate(f"{hook}.setTime(3.0)")
    truth = canvas_checksum(browser, "belief-map")
    browser.evaluate("(() => { const s = document.getElementById('belief'); s.value = '5'; s.dispatchEvent(new Event('change')); })()")
    panel = belief_panel(browser)
    assert panel["belief"] == "5" and panel["kept"] == "1" and panel["sample"] == "3" and "Robot 5's belief" in panel["title"]
    belief = canvas_checksum(browser, "belief-map")
    assert belief[1] > 20 and belief != truth, "the kept robot's belief canvas is blank or shows the truth"
    browser.evaluate(f"{hook}.selectBelief(2)")
    panel = belief_panel(browser)
    assert panel["kept"] == "0" and panel["sample"] == "-1"
    assert "Robot 2's belief is not kept: the replay keeps the beliefs of 2 robots (run.replay_robots)" in panel["legend"]
    assert canvas_checksum(browser, "belief-map") != belief, "robot 2 shows robot 5's map"
    assert page_errors(browser) == []
