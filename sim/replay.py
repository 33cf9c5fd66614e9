"""Write a run directory's replay page: one self-contained HTML file that plays the run.

`gbpswarm run SCENARIO --out DIR` leaves DIR/{summary.json, trajectories.csv, timeseries.csv,
field.npy, replay.npz}; `write_replay(DIR)` reads them and writes DIR/replay.html:

    from sim.replay import write_replay
    write_replay("out/run")              # -> Path("out/run/replay.html")
    python -m sim.replay out/run         # the same from a shell

The page needs no network and loads nothing: every number is embedded in the file (gzip-compressed
typed arrays in base64, inflated by the browser's DecompressionStream), drawn with plain
JavaScript on 2-D canvases. It opens from the file system in any current browser (Chrome/Edge 80+,
Firefox 113+, Safari 16.4+).

What it shows: the true field (grey, dark = low psi) with the robots as discs of radius r_R
(at least 3 px), each with its id (a label up to 30 robots; always on hover); toggles for the
paths so far, the planned horizons, the goals, the radio links (robots within r_C of each other)
and the r_C and r_S circles; beside it one robot's belief of the field (belief mean of psi per
cell, cells the robot has not visited tinted blue) or the true cell values; under both, the
coverage and RMS curves with a cursor at the current time. Controls: play/pause, speed (0.5x to
64x), a time slider; keys: space plays/pauses, left/right step one frame. Clicking a robot shows
its belief; clicking the curves seeks. A run without replay.npz (hybrid-pso) still plays: the plan,
goal and belief controls are disabled.

What is embedded, and how it stays small (a 1000 s, 20-robot, 400-cell run gives about 1 MB):
- positions: float32 at every recorded step, or at most MAX_FRAMES frames evenly chosen (first
  and last included) for long runs, exact at those frames; the page interpolates linearly
  between frames;
- the field downsampled to at most MAX_FIELD_PX pixels a side, 8-bit grey;
- plans and goals: uint16 positions quantised over [-D/4, 5D/4] (D / 43690 resolution; 65535 =
  not reported), at most PLAN_VALUES_MAX values (frames dropped evenly beyond that);
- beliefs: psi as the run stored it (uint8 of psi * 255) and visited flags, delta-coded in time,
  at most BELIEF_VALUES_MAX robot-cells in all (samples dropped evenly beyond that).

Test hook, set once the page is ready (then also `document.body.dataset.ready == "1"`):

    window.gbpswarmReplay = {
      ready: true,
      setTime(t_s)        -> the time shown (t clamped to [0, duration]); draws synchronously,
      play(), pause(),
      setSpeed(x),        setToggle(name, on),      selectBelief("truth" | robot index),
      robotPixel(i)       -> [x, y]: robot i's centre at the shown time in CSS pixels of the map
                             canvas (#map) from its top-left corner (== canvas pixels when
                             devicePixelRatio is 1),
      worldToPixel(x_m, y_m) -> [x, y], the same mapping for any point,
      geometry()          -> {width, height, pad, scale, size_m, dpr}: x = pad + x_m * scale,
                             y = pad + (size_m - y_m) * scale,
      links()             -> [[i, j], ...] the radio links drawn at the shown time,
      state()             -> {time, frame, playing, speed, toggles, belief, belief_sample,
                              plan_frame, duration, n_robots, has_replay, links, renders},
    }

`toggles` has the keys paths, plans, goals, links, comm (r_C circles), sensor (r_S circles).
The controls are #play, #speed, #time, #toggle-<name> checkboxes and #belief; the map canvas
#map carries data-time and data-frame, the belief canvas #belief-map data-belief and data-sample.

The live page of `gbpswarm watch` (sim.watch) is this page with the same view (VIEW_SCRIPT: the
map, belief and curve panels, the toggles and belief selector) fed from the running swarm
instead of the embedded frames (REPLAY_DATA) and the player (REPLAY_PLAYER).
"""

from __future__ import annotations

import base64
import csv
import gzip
import html
import json
import math
import os
import sys
import zipfile
from pathlib import Path

import numpy as np

from .field import cell_values

MAX_FRAMES = 2000
MAX_FIELD_PX = 500
PLAN_VALUES_MAX = 1_500_000
BELIEF_VALUES_MAX = 10_000_000
SPEEDS = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
NAN_U16 = 65535


def write_replay(run_dir: str | Path) -> Path:
    """Write run_dir/replay.html (whole, then renamed) and return its path."""
    run_dir = Path(run_dir)
    data = replay_data(run_dir)
    out = run_dir / "replay.html"
    partial = out.with_name(out.name + ".partial")
    partial.write_text(render_html(data), encoding="utf-8")
    os.replace(partial, out)
    return out


# --- reading a run directory -------------------------------------------------------------------


class ReplayError(ValueError):
    """A run directory whose files are missing, truncated or not what `gbpswarm run` writes."""


def replay_data(run_dir: Path) -> dict:
    """Everything the page needs, as a JSON-able dict with compact base64 arrays."""
    summary_path, trajectories_path = run_dir / "summary.json", run_dir / "trajectories.csv"
    for path in (summary_path, trajectories_path):
        if not path.is_file():
            raise ReplayError(f"{path} is missing: {run_dir} is not a run directory made by `gbpswarm run --out`")
    try:
        return _replay_data(run_dir, summary_path, trajectories_path)
    except (OSError, EOFError, ValueError, KeyError, IndexError, TypeError, zipfile.BadZipFile) as error:
        raise ReplayError(
            f"{run_dir} cannot be replayed, a file of it is truncated or not gbpswarm's ({type(error).__name__}: {error});"
            f" write the run again with `gbpswarm run SCENARIO --out {run_dir} --force`"
        ) from None


def _replay_data(run_dir: Path, summary_path: Path, trajectories_path: Path) -> dict:
    summary = json.loads(summary_path.read_text())
    meta = scenario_meta(summary, run_dir.name)
    size_m, cell_m, side = meta["size_m"], meta["cell_m"], meta["side"]

    n_hint = int(summary.get("scenario", {}).get("robots", {}).get("count", 0))
    times, positions = read_trajectories(trajectories_path, n_hint)
    n_robots = positions.shape[1]
    frames = subsample(len(times), MAX_FRAMES)
    duration = float(times[-1]) if len(times) else 0.0

    meta.update({
        "n_robots": n_robots,
        "duration_s": duration,
        "steps": len(times),
        "frame_stride": (len(times) - 1) / max(1, len(frames) - 1),
        "coverage_final": summary.get("coverage_final"),
        "rms_final": summary.get("rms_final"),
        "collisions": summary.get("collisions"),
        "speeds": list(SPEEDS),
        "speed": default_speed(duration),
    })
    data: dict = {
        "meta": meta,
        "frames": {
            "times": pack(times[frames].astype("<f8")),
            "pos": pack(positions[frames].astype("<f4")),
        },
        "field": None,
        "cells_truth": None,
        "series": read_timeseries(run_dir / "timeseries.csv"),
        "replay": None,
    }
    field_path = run_dir / "field.npy"
    if field_path.is_file():
        data["field"], data["cells_truth"] = field_data(np.asarray(np.load(field_path), dtype=np.float64), size_m, cell_m)
    replay_path = run_dir / "replay.npz"
    if replay_path.is_file():
        with np.load(replay_path) as replay:
            data["replay"] = pack_replay(dict(replay), size_m, side * side, n_robots)
    return data


def scenario_meta(summary: dict, default_name: str) -> dict:
    """What the page says about a run and the sizes it draws to, from summary.json; a live view
    passes {"scenario": the announced scenario}."""
    scenario = summary.get("scenario", {})
    world, robots = scenario.get("world", {}), scenario.get("robots", {})
    run, radio, about = scenario.get("run", {}), scenario.get("radio", {}), scenario.get("scenario", {})
    size_m = float(world.get("size_m", 100.0))
    cell_m = float(world.get("cell_m", 10.0))
    return {
        "name": about.get("name") or summary.get("scenario_name") or default_name,
        "description": about.get("description", ""),
        "task": summary.get("task", about.get("task", "")),
        "method": summary.get("method", about.get("method", "")),
        "seed": summary.get("seed", about.get("seed")),
        "size_m": size_m,
        "cell_m": cell_m,
        "side": max(1, round(size_m / cell_m)),
        "sensor_radius_m": float(world.get("sensor_radius_m", 10.0)),
        "comm_radius_m": float(radio.get("comm_radius_m", summary.get("comm_radius_m", 30.0))),
        "robot_radius_m": float(robots.get("radius_m", 1.0)),
        "dt_s": float(run.get("dt_s", 0.1)),
    }


def field_data(image: np.ndarray, size_m: float, cell_m: float) -> tuple[dict, str]:
    """The true field as the page draws it (8-bit grey, rows from the top) and its true cell
    values (uint8), packed."""
    grey = downsample(image, MAX_FIELD_PX)
    cells = cell_values(image, size_m, cell_m)
    return {"width": grey.shape[1], "height": grey.shape[0], "grey": pack(grey[::-1].copy())}, pack(to_u8(cells).reshape(-1))


def read_trajectories(path: Path, n_hint: int) -> tuple[np.ndarray, np.ndarray]:
    """(times (T,), positions (T, n, 2)) from trajectories.csv; NaN where a robot has no row."""
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if table.size == 0:
        raise ValueError(f"{path} has no rows")
    times, step = np.unique(np.round(table[:, 0], 9), return_inverse=True)
    robot = table[:, 1].astype(np.int64)
    n = max(n_hint, int(robot.max()) + 1)
    positions = np.full((len(times), n, 2), np.nan)
    positions[step, robot] = table[:, 2:4]
    return times, positions


def read_timeseries(path: Path) -> dict:
    columns = ("time_s", "coverage", "rms", "found_fraction", "rms_bound")
    series: dict[str, list] = {name: [] for name in columns}
    if not path.is_file():
        return series
    with path.open(newline="") as handle:
        for row in csv.DictReader(handle):
            for name in columns:
                value = (row.get(name) or "").strip()
                number = float(value) if value else math.nan
                series[name].append(round(number, 7) if math.isfinite(number) else None)
    return series


def pack_replay(replay: dict, size_m: float, cells: int, n_robots: int) -> dict | None:
    """Plans, goals and beliefs of replay.npz, subsampled to the budgets and packed."""
    out: dict = {"plan_times": None, "horizon": 0, "belief_times": None}
    plans = replay.get("plans")
    if plans is not None and plans.ndim == 4 and plans.shape[0] > 0 and plans.shape[1] == n_robots:
        n_frames, _, horizon, _ = plans.shape
        keep = subsample(n_frames, max(2, PLAN_VALUES_MAX // max(1, n_robots * horizon * 2)))
        out["plan_times"] = pack(np.asarray(replay["frame_time_s"], dtype="<f8")[keep])
        out["horizon"] = int(horizon)
        out["plans"] = pack(quantise(plans[keep], size_m))
        out["goals"] = pack(quantise(replay["goals"][keep], size_m))
    psi = replay.get("psi_uint8")
    if psi is not None and psi.ndim == 3 and psi.shape[0] > 0 and psi.shape[1:] == (n_robots, cells):
        keep = subsample(psi.shape[0], max(2, BELIEF_VALUES_MAX // max(1, n_robots * cells)))
        out["belief_times"] = pack(np.asarray(replay["belief_time_s"], dtype="<f8")[keep])
        out["psi"] = pack(delta_in_time(psi[keep].astype(np.uint8)))
        out["visited"] = pack(delta_in_time(replay["visited"][keep].astype(np.uint8)))
    if out["plan_times"] is None and out["belief_times"] is None:
        return None
    out["quant_lo"], out["quant_step"] = quant_range(size_m)
    return out


# --- encodings ---------------------------------------------------------------------------------


def pack(array: np.ndarray) -> str:
    """Little-endian bytes of the array, gzip-compressed (deterministically), in base64."""
    raw = np.ascontiguousarray(array).tobytes()
    return base64.b64encode(gzip.compress(raw, compresslevel=6, mtime=0)).decode("ascii")


def subsample(count: int, limit: int) -> np.ndarray:
    """At most `limit` indices of range(count), evenly spread, first and last included."""
    if count <= limit:
        return np.arange(count)
    return np.unique(np.round(np.linspace(0, count - 1, limit)).astype(np.int64))


def quant_range(size_m: float) -> tuple[float, float]:
    return -0.25 * size_m, 1.5 * size_m / (NAN_U16 - 1)


def quantise(values: np.ndarray, size_m: float) -> np.ndarray:
    lo, step = quant_range(size_m)
    values = np.asarray(values, dtype=np.float64)
    q = np.clip(np.round((values - lo) / step), 0, NAN_U16 - 1)
    return np.where(np.isfinite(values), q, NAN_U16).astype("<u2")


def delta_in_time(array: np.ndarray) -> np.ndarray:
    """Each sample minus the one before it, modulo 256 (the first kept as is): mostly zeros."""
    out = array.copy()
    out[1:] = array[1:] - array[:-1]
    return out


def to_u8(values: np.ndarray) -> np.ndarray:
    return np.round(np.clip(np.nan_to_num(values, nan=0.0), 0.0, 1.0) * 255).astype(np.uint8)


def downsample(image: np.ndarray, limit: int) -> np.ndarray:
    """The field as 8-bit grey, box-filtered to at most `limit` pixels a side."""
    grey = to_u8(image)
    rows, cols = grey.shape
    if max(rows, cols) <= limit:
        return grey
    from PIL import Image

    ratio = limit / max(rows, cols)
    size = (max(1, round(cols * ratio)), max(1, round(rows * ratio)))
    return np.asarray(Image.fromarray(grey, mode="L").resize(size, Image.BOX))


def default_speed(duration_s: float) -> float:
    """The slowest speed that plays the run in about a minute or less."""
    for speed in SPEEDS[1:]:
        if duration_s / speed <= 60.0:
            return speed
    return SPEEDS[-1]


def embed_json(data: dict) -> str:
    """JSON safe inside a <script> element, and with no "scheme://" text in it."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026").replace("://", ":\\/\\/")


# --- the page ----------------------------------------------------------------------------------


def render_html(data: dict) -> str:
    meta = data["meta"]
    speeds = "".join(
        f'<option value="{s:g}"{" selected" if s == meta["speed"] else ""}>{s:g}&times;</option>' for s in SPEEDS
    )
    return render_page(
        data, f"gbpswarm replay: {meta['name']}", PLAYER.replace("@SPEEDS@", speeds), SCRIPT,
        f"{meta['duration_s']:g} s simulated",
    )


def render_page(data: dict, title: str, player: str, script: str, last_fact: str) -> str:
    """A page of the run view: header, `player` then the view's controls, the map, belief and
    curve panels, and `script` over the embedded `data`."""
    meta = data["meta"]
    facts = [
        str(meta["task"]).replace("_", " "),
        str(meta["method"]),
        f"{meta['n_robots']} robots",
        f"D = {meta['size_m']:g} m",
        f"r_C = {meta['comm_radius_m']:g} m",
        f"r_S = {meta['sensor_radius_m']:g} m",
        f"seed {meta['seed']}" if meta["seed"] is not None else "",
        last_fact,
    ]
    subtitle = " · ".join(html.escape(f) for f in facts if f)
    return (
        PAGE.replace("@TITLE@", html.escape(title))
        .replace("@SUBTITLE@", subtitle)
        .replace("@DESCRIPTION@", html.escape(str(meta.get("description") or "")))
        .replace("@PLAYER@", player)
        .replace("@SCRIPT@", script)
        .replace("@DATA@", embed_json(data))
    )


PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>@TITLE@</title>
<style>
  :root { --ink: #1d2430; --muted: #5e6878; --line: #d9dee6; --card: #ffffff; --bg: #eef1f5; --accent: #2563eb; }
  * { box-sizing: border-box; }
  main { display: inline-block; }
  body { margin: 0; padding: 14px 18px 24px; font: 13px/1.4 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif;
         color: var(--ink); background: var(--bg); }
  header h1 { font-size: 17px; margin: 0 0 2px; font-weight: 650; }
  header .sub { color: var(--muted); }
  header .desc { color: var(--muted); font-style: italic; }
  .card { background: var(--card); border: 1px solid var(--line); border-radius: 8px; padding: 10px 12px; }
  .controls { display: flex; flex-wrap: wrap; align-items: center; gap: 8px 16px; margin: 10px 0; }
  .controls .group { display: flex; align-items: center; gap: 6px; }
  .controls label { white-space: nowrap; cursor: pointer; user-select: none; }
  .controls label.disabled { color: #a0a7b3; cursor: default; }
  button#play { width: 84px; padding: 4px 0; font: inherit; font-weight: 600; border: 1px solid var(--accent);
                background: var(--accent); color: #fff; border-radius: 6px; cursor: pointer; }
  button#play.playing { background: #fff; color: var(--accent); }
  select { font: inherit; padding: 2px 4px; }
  input#time { width: 340px; }
  #clock { font-variant-numeric: tabular-nums; min-width: 118px; display: inline-block; }
  .panels { display: flex; flex-wrap: wrap; gap: 14px; }
  .panel h2 { font-size: 13px; font-weight: 600; margin: 0 0 6px; }
  .panel h2 span { font-weight: 400; color: var(--muted); }
  .legend { color: var(--muted); margin-top: 4px; font-size: 12px; max-width: 560px; }
  .swatch { display: inline-block; width: 11px; height: 11px; border-radius: 2px; vertical-align: -1px; margin-right: 3px;
            border: 1px solid #0003; }
  canvas { display: block; }
  #map { cursor: crosshair; }
  #curves { cursor: pointer; }
  #tip { position: fixed; pointer-events: none; background: #1d2430e6; color: #fff; padding: 3px 7px; border-radius: 4px;
         font-size: 12px; white-space: nowrap; }
  #error { color: #b91c1c; font-weight: 600; margin: 10px 0; }
  .curves-card { margin-top: 14px; }
</style>
</head>
<body data-ready="0">
<main>
<header>
  <h1>@TITLE@</h1>
  <div class="sub">@SUBTITLE@</div>
  <div class="desc">@DESCRIPTION@</div>
</header>
<div id="error" hidden></div>
<div class="card controls" id="controls">
@PLAYER@
  <div class="group" id="toggles">
    <label><input type="checkbox" id="toggle-paths" checked> paths</label>
    <label><input type="checkbox" id="toggle-plans" checked> planned horizons</label>
    <label><input type="checkbox" id="toggle-goals" checked> goals</label>
    <label><input type="checkbox" id="toggle-links" checked> radio links</label>
    <label><input type="checkbox" id="toggle-comm"> r<sub>C</sub> circles</label>
    <label><input type="checkbox" id="toggle-sensor" checked> r<sub>S</sub> circles</label>
  </div>
  <div class="group">
    <label>belief <select id="belief"><option value="truth">truth</option></select></label>
  </div>
</div>
<div class="panels">
  <div class="card panel">
    <h2>True field &psi; <span id="map-title"></span></h2>
    <canvas id="map"></canvas>
    <div class="legend">Grey: true &psi; (dark = low). Discs: robots (radius r<sub>R</sub>), coloured by id; thin lines: paths;
      thick lines: planned horizons; &times;: goals; cyan: radio links (within r<sub>C</sub>).</div>
  </div>
  <div class="card panel">
    <h2 id="belief-title">Belief</h2>
    <canvas id="belief-map"></canvas>
    <div class="legend" id="belief-legend"></div>
  </div>
</div>
<div class="card curves-card">
  <canvas id="curves"></canvas>
</div>
</main>
<div id="tip" hidden></div>
<script type="application/json" id="gbpswarm-data">@DATA@</script>
<script>
@SCRIPT@
</script>
</body>
</html>
"""

PLAYER = """  <div class="group">
    <button id="play" type="button" title="play / pause (space)">&#9654; Play</button>
    <label>speed <select id="speed">@SPEEDS@</select></label>
  </div>
  <div class="group">
    <input id="time" type="range" min="0" max="1" step="any" value="0" aria-label="time">
    <span id="clock">loading&hellip;</span>
  </div>"""

SCRIPT_START = r"""
"use strict";
(async function () {
  const $ = (id) => document.getElementById(id);
  function fail(message) {
    $("error").textContent = message;
    $("error").hidden = false;
    document.body.dataset.ready = "error";
  }
  if (typeof DecompressionStream === "undefined" || typeof Blob.prototype.stream !== "function") {
    fail("This browser cannot inflate the embedded data (no DecompressionStream): open this page in a current " +
         "Chrome, Edge, Firefox or Safari.");
    return;
  }
  const RAW = JSON.parse($("gbpswarm-data").textContent);
  async function unpack(b64, Type) {
    if (b64 == null) return null;
    const text = atob(b64);
    const bytes = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) bytes[i] = text.charCodeAt(i);
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
    return new Type(await new Response(stream).arrayBuffer());
  }
  const M = RAW.meta, N = M.n_robots, D = M.size_m, SIDE = M.side, CELLS = SIDE * SIDE;
  let fieldCanvas = null;
  if (RAW.field) {
    const grey = await unpack(RAW.field.grey, Uint8Array);
    fieldCanvas = greyCanvas(grey, RAW.field.width, RAW.field.height, null);
  }
  const cellsTruth = await unpack(RAW.cells_truth, Uint8Array);
"""

REPLAY_DATA = r"""
  // ---- data ----
  const times = await unpack(RAW.frames.times, Float64Array);
  const pos = await unpack(RAW.frames.pos, Float32Array);
  const F = times.length, DURATION = F ? times[F - 1] : 0;
  const R = RAW.replay;
  let planTimes = null, plans = null, goals = null, K = 0, beliefTimes = null, psi = null, visited = null;
  if (R) {
    const dequant = (q) => {
      const out = new Float32Array(q.length);
      for (let i = 0; i < q.length; i++) out[i] = q[i] === 65535 ? NaN : R.quant_lo + q[i] * R.quant_step;
      return out;
    };
    if (R.plan_times) {
      planTimes = await unpack(R.plan_times, Float64Array);
      plans = dequant(await unpack(R.plans, Uint16Array));
      goals = dequant(await unpack(R.goals, Uint16Array));
      K = R.horizon;
    }
    if (R.belief_times) {
      beliefTimes = await unpack(R.belief_times, Float64Array);
      psi = undelta(await unpack(R.psi, Uint8Array), N * CELLS);
      visited = undelta(await unpack(R.visited, Uint8Array), N * CELLS);
    }
  }
  function undelta(a, stride) {
    for (let i = stride; i < a.length; i++) a[i] = (a[i] + a[i - stride]) & 255;
    return a;
  }
  const S_ = RAW.series;
  const HAS_PLANS = !!plans, HAS_BELIEFS = !!psi;
"""

VIEW_SCRIPT = r"""
  // ---- geometry ----
  const DPR = window.devicePixelRatio || 1;
  const MAP = 560, PAD = 14, SCALE = (MAP - 2 * PAD) / D;
  const RADIUS_PX = Math.max(3, M.robot_radius_m * SCALE);
  const px = (x) => PAD + x * SCALE, py = (y) => PAD + (D - y) * SCALE;
  function setup(canvas, w, h) {
    canvas.width = Math.round(w * DPR); canvas.height = Math.round(h * DPR);
    canvas.style.width = w + "px"; canvas.style.height = h + "px";
    const g = canvas.getContext("2d");
    g.setTransform(DPR, 0, 0, DPR, 0, 0);
    return g;
  }
  const mapCanvas = $("map"), beliefCanvas = $("belief-map"), curvesCanvas = $("curves");
  const mapCtx = setup(mapCanvas, MAP, MAP), beliefCtx = setup(beliefCanvas, MAP, MAP);
  const CW = 2 * MAP + 40, CH = 200;
  const curvesCtx = setup(curvesCanvas, CW, CH);
  const pathsCanvas = document.createElement("canvas");
  const pathsCtx = setup(pathsCanvas, MAP, MAP);

  const hue = (i) => (i * 137.508 + 200) % 360;
  const fill = [], stroke = [];
  for (let i = 0; i < N; i++) {
    fill.push(`hsl(${hue(i).toFixed(1)}, 85%, 55%)`);
    stroke.push(`hsl(${hue(i).toFixed(1)}, 90%, 35%)`);
  }

  function greyCanvas(grey, w, h, tint) {
    const c = document.createElement("canvas");
    c.width = w; c.height = h;
    const g = c.getContext("2d"), img = g.createImageData(w, h);
    for (let i = 0; i < w * h; i++) {
      let r = grey[i], gg = grey[i], b = grey[i];
      if (tint && tint[i]) { r = r * 0.55 + 40 * 0.45; gg = gg * 0.55 + 110 * 0.45; b = b * 0.55 + 235 * 0.45; }
      img.data[4 * i] = r; img.data[4 * i + 1] = gg; img.data[4 * i + 2] = b; img.data[4 * i + 3] = 255;
    }
    g.putImageData(img, 0, 0);
    return c;
  }

  // ---- state ----
  const S = {
    time: 0, frame: 0, playing: false, speed: M.speed, belief: "truth", renders: 0,
    toggles: { paths: true, plans: HAS_PLANS, goals: HAS_PLANS, links: true, comm: false, sensor: true },
  };
  const cur = new Float32Array(N * 2);
  let linkList = [], planFrame = -1, beliefSample = -1;

  function lastAtOrBefore(arr, t) {  // largest k with arr[k] <= t, or -1
    if (!arr || !arr.length || t < arr[0] - 1e-9) return -1;
    let lo = 0, hi = arr.length - 1;
    while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (arr[mid] <= t + 1e-9) lo = mid; else hi = mid - 1; }
    return lo;
  }

  // ---- map ----
  // The paths so far live on their own layer, drawn on incrementally; snapshots of it every CHECK
  // frames make seeking back (or far ahead, once seen) cost at most CHECK frames of drawing.
  let pathsUpTo = -1;
  const CHECK = Math.max(100, Math.ceil(F / 12)), snapshots = [];
  function pathSegments(from, to) {
    pathsCtx.lineWidth = 1.6; pathsCtx.lineJoin = "round"; pathsCtx.lineCap = "round";
    for (let i = 0; i < N; i++) {
      pathsCtx.strokeStyle = stroke[i];
      pathsCtx.beginPath();
      let pen = false;
      for (let f = from; f <= to; f++) {
        const x = pos[(f * N + i) * 2], y = pos[(f * N + i) * 2 + 1];
        if (Number.isNaN(x)) { pen = false; continue; }
        if (pen) pathsCtx.lineTo(px(x), py(y)); else { pathsCtx.moveTo(px(x), py(y)); pen = true; }
      }
      pathsCtx.stroke();
    }
  }
  function updatePaths(k) {
    if (k === pathsUpTo) return;
    const c = Math.floor(k / CHECK);
    if (k < pathsUpTo || (snapshots[c] && c * CHECK > pathsUpTo)) {
      pathsCtx.save(); pathsCtx.setTransform(1, 0, 0, 1, 0, 0);
      pathsCtx.clearRect(0, 0, pathsCanvas.width, pathsCanvas.height);
      if (c > 0 && snapshots[c]) pathsCtx.drawImage(snapshots[c], 0, 0);
      pathsCtx.restore();
      pathsUpTo = c > 0 && snapshots[c] ? c * CHECK : -1;
    }
    while (pathsUpTo < k) {
      const from = Math.max(pathsUpTo, 0), to = Math.min(k, (Math.floor(from / CHECK) + 1) * CHECK);
      pathSegments(from, to);
      pathsUpTo = to;
      if (to % CHECK === 0 && !snapshots[to / CHECK]) {
        const snap = document.createElement("canvas");
        snap.width = pathsCanvas.width; snap.height = pathsCanvas.height;
        snap.getContext("2d").drawImage(pathsCanvas, 0, 0);
        snapshots[to / CHECK] = snap;
      }
    }
  }
  function circles(g, radius, strokeAlpha, fillAlpha, dashed) {
    g.save();
    g.lineWidth = 1;
    if (dashed) g.setLineDash([4, 4]);
    for (let i = 0; i < N; i++) {
      const x = cur[2 * i], y = cur[2 * i + 1];
      if (Number.isNaN(x)) continue;
      g.beginPath(); g.arc(px(x), py(y), radius * SCALE, 0, 2 * Math.PI);
      if (fillAlpha > 0) { g.globalAlpha = fillAlpha; g.fillStyle = fill[i]; g.fill(); }
      g.globalAlpha = strokeAlpha; g.strokeStyle = stroke[i]; g.stroke();
    }
    g.restore();
  }
  function computeLinks() {
    linkList = [];
    const r2 = M.comm_radius_m * M.comm_radius_m;
    for (let i = 0; i < N; i++) {
      const xi = cur[2 * i], yi = cur[2 * i + 1];
      if (Number.isNaN(xi)) continue;
      for (let j = i + 1; j < N; j++) {
        const dx = cur[2 * j] - xi, dy = cur[2 * j + 1] - yi;
        if (dx * dx + dy * dy <= r2) linkList.push([i, j]);
      }
    }
  }
  function drawRobots(g, radius, labels, highlight, faint) {
    if (labels) {
      g.font = "600 11px system-ui, sans-serif"; g.textBaseline = "middle"; g.lineWidth = 3;
      g.strokeStyle = "rgba(255,255,255,0.85)"; g.fillStyle = "#111";
      for (let i = 0; i < N; i++) {
        const x = cur[2 * i], y = cur[2 * i + 1];
        if (Number.isNaN(x)) continue;
        const lx = px(x) + radius + 3, ly = py(y) - radius - 2;
        g.strokeText(String(i), lx, ly); g.fillText(String(i), lx, ly);
      }
    }
    for (let i = 0; i < N; i++) {
      const x = cur[2 * i], y = cur[2 * i + 1];
      if (Number.isNaN(x)) continue;
      g.beginPath(); g.arc(px(x), py(y), radius, 0, 2 * Math.PI);
      g.globalAlpha = faint && i !== highlight ? 0.45 : 1;
      g.fillStyle = fill[i]; g.fill();
      g.lineWidth = 1.2; g.strokeStyle = "#111"; g.stroke();
      if (i === highlight) {
        g.beginPath(); g.arc(px(x), py(y), radius + 3, 0, 2 * Math.PI);
        g.lineWidth = 2; g.strokeStyle = "#fff"; g.stroke();
        g.beginPath(); g.arc(px(x), py(y), radius + 4.5, 0, 2 * Math.PI);
        g.lineWidth = 1.2; g.strokeStyle = "#111"; g.stroke();
      }
    }
    g.globalAlpha = 1;
  }
  function worldFrame(g) {
    g.fillStyle = "#f7f8fa"; g.fillRect(0, 0, MAP, MAP);
  }
  function grid(g) {
    if (SIDE > 60) return;
    g.save(); g.strokeStyle = "rgba(255,255,255,0.16)"; g.lineWidth = 1; g.beginPath();
    for (let c = 1; c < SIDE; c++) {
      const v = PAD + c * M.cell_m * SCALE;
      g.moveTo(v, PAD); g.lineTo(v, MAP - PAD); g.moveTo(PAD, v); g.lineTo(MAP - PAD, v);
    }
    g.stroke(); g.restore();
    g.strokeStyle = "#333"; g.lineWidth = 1; g.strokeRect(PAD - 0.5, PAD - 0.5, D * SCALE + 1, D * SCALE + 1);
  }
  function drawMap() {
    const g = mapCtx, T = S.toggles;
    worldFrame(g);
    if (fieldCanvas) {
      g.imageSmoothingEnabled = true;
      g.drawImage(fieldCanvas, PAD, PAD, D * SCALE, D * SCALE);
    } else { g.fillStyle = "#9aa0a8"; g.fillRect(PAD, PAD, D * SCALE, D * SCALE); }
    grid(g);
    g.save();
    g.beginPath(); g.rect(0, 0, MAP, MAP); g.clip();
    if (T.paths) {
      updatePaths(S.frame);
      g.globalAlpha = 0.8;
      g.drawImage(pathsCanvas, 0, 0, MAP, MAP);
      g.lineWidth = 1.6; g.lineCap = "round";
      for (let i = 0; i < N; i++) {
        const x = pos[(S.frame * N + i) * 2], y = pos[(S.frame * N + i) * 2 + 1];
        if (Number.isNaN(x) || Number.isNaN(cur[2 * i])) continue;
        g.strokeStyle = stroke[i]; g.beginPath(); g.moveTo(px(x), py(y)); g.lineTo(px(cur[2 * i]), py(cur[2 * i + 1])); g.stroke();
      }
      g.globalAlpha = 1;
    }
    if (T.sensor) circles(g, M.sensor_radius_m, 0.7, 0.10, false);
    if (T.comm) circles(g, M.comm_radius_m, 0.55, 0, true);
    computeLinks();
    if (T.links) {
      g.save(); g.strokeStyle = "rgba(0, 215, 255, 0.85)"; g.lineWidth = 1.3; g.beginPath();
      for (const [i, j] of linkList) { g.moveTo(px(cur[2 * i]), py(cur[2 * i + 1])); g.lineTo(px(cur[2 * j]), py(cur[2 * j + 1])); }
      g.stroke(); g.restore();
    }
    if (T.goals && goals && planFrame >= 0) {
      g.save(); g.setLineDash([3, 4]); g.lineWidth = 1; g.globalAlpha = 0.6;
      for (let i = 0; i < N; i++) {
        const gx = goals[(planFrame * N + i) * 2], gy = goals[(planFrame * N + i) * 2 + 1];
        if (Number.isNaN(gx) || Number.isNaN(cur[2 * i])) continue;
        g.strokeStyle = stroke[i]; g.beginPath(); g.moveTo(px(cur[2 * i]), py(cur[2 * i + 1])); g.lineTo(px(gx), py(gy)); g.stroke();
      }
      g.restore();
      g.save(); g.lineCap = "round";
      for (let i = 0; i < N; i++) {
        const gx = goals[(planFrame * N + i) * 2], gy = goals[(planFrame * N + i) * 2 + 1];
        if (Number.isNaN(gx)) continue;
        const X = px(gx), Y = py(gy), s = 5;
        g.beginPath(); g.moveTo(X - s, Y - s); g.lineTo(X + s, Y + s); g.moveTo(X - s, Y + s); g.lineTo(X + s, Y - s);
        g.strokeStyle = "#fff"; g.lineWidth = 4.5; g.stroke();
        g.strokeStyle = stroke[i]; g.lineWidth = 2.2; g.stroke();
      }
      g.restore();
    }
    if (T.plans && plans && planFrame >= 0) {
      g.save(); g.lineJoin = "round"; g.lineCap = "round";
      for (let i = 0; i < N; i++) {
        const base = (planFrame * N + i) * K * 2;
        if (Number.isNaN(plans[base])) continue;
        g.beginPath();
        for (let k = 0; k < K; k++) {
          const X = px(plans[base + 2 * k]), Y = py(plans[base + 2 * k + 1]);
          if (k) g.lineTo(X, Y); else g.moveTo(X, Y);
        }
        g.strokeStyle = "rgba(255,255,255,0.9)"; g.lineWidth = 5; g.stroke();
        g.strokeStyle = fill[i]; g.lineWidth = 3; g.stroke();
        g.fillStyle = stroke[i];
        for (let k = 1; k < K; k++) {
          g.beginPath(); g.arc(px(plans[base + 2 * k]), py(plans[base + 2 * k + 1]), 1.6, 0, 2 * Math.PI); g.fill();
        }
      }
      g.restore();
    }
    const sel = S.belief === "truth" ? -1 : S.belief;
    drawRobots(g, RADIUS_PX, N <= 30, sel, false);
    g.restore();
    mapCanvas.dataset.time = S.time.toFixed(3);
    mapCanvas.dataset.frame = String(S.frame);
  }

  // ---- belief ----
  let beliefKey = null, beliefCells = null;
  function beliefImage() {
    const key = S.belief + ":" + (S.belief === "truth" ? 0 : beliefSample);
    if (key === beliefKey) return beliefCells;
    beliefKey = key;
    const grey = new Uint8Array(CELLS), tint = new Uint8Array(CELLS);
    // cell index = row * SIDE + col, row along y (up); canvas rows go down
    const put = (src, off, dst) => {
      for (let r = 0; r < SIDE; r++) for (let c = 0; c < SIDE; c++) dst[(SIDE - 1 - r) * SIDE + c] = src[off + r * SIDE + c];
    };
    if (S.belief === "truth") { if (cellsTruth) put(cellsTruth, 0, grey); else grey.fill(150); }
    else if (beliefSample >= 0) {
      const off = (beliefSample * N + S.belief) * CELLS;
      put(psi, off, grey);
      const v = new Uint8Array(CELLS); put(visited, off, v);
      for (let i = 0; i < CELLS; i++) tint[i] = v[i] ? 0 : 1;
    } else { grey.fill(255); tint.fill(1); }
    beliefCells = greyCanvas(grey, SIDE, SIDE, S.belief === "truth" ? null : tint);
    return beliefCells;
  }
  function drawBelief() {
    const g = beliefCtx;
    worldFrame(g);
    g.imageSmoothingEnabled = false;
    g.drawImage(beliefImage(), PAD, PAD, D * SCALE, D * SCALE);
    grid(g);
    const sel = S.belief === "truth" ? -1 : S.belief;
    g.save(); g.beginPath(); g.rect(0, 0, MAP, MAP); g.clip();
    if (sel >= 0 && !Number.isNaN(cur[2 * sel])) {
      const X = px(cur[2 * sel]), Y = py(cur[2 * sel + 1]);
      g.beginPath(); g.arc(X, Y, M.sensor_radius_m * SCALE, 0, 2 * Math.PI);
      g.fillStyle = "rgba(255, 200, 0, 0.15)"; g.fill(); g.strokeStyle = "rgba(255, 170, 0, 0.95)"; g.lineWidth = 1.5; g.stroke();
      g.beginPath(); g.arc(X, Y, M.comm_radius_m * SCALE, 0, 2 * Math.PI);
      g.setLineDash([4, 4]); g.strokeStyle = "rgba(0, 200, 255, 0.9)"; g.lineWidth = 1.2; g.stroke(); g.setLineDash([]);
    }
    drawRobots(g, RADIUS_PX, false, sel, sel >= 0);
    g.restore();
    let title, legend;
    if (S.belief === "truth") {
      title = "True &psi; per cell <span>(minimum over each " + M.cell_m + " m cell: what the beliefs should reach)</span>";
      legend = HAS_BELIEFS ? "Pick a robot in <b>belief</b> (or click one on the map) to see its belief of the field."
                           : "This run recorded no beliefs (no replay.npz, e.g. a hybrid-pso run): plans, goals and beliefs are unavailable.";
    } else {
      let seen = 0;
      if (beliefSample >= 0) { const off = (beliefSample * N + S.belief) * CELLS; for (let i = 0; i < CELLS; i++) seen += visited[off + i]; }
      const at = beliefSample >= 0 ? beliefTimes[beliefSample].toFixed(1) + " s" : "none yet";
      title = `Robot ${S.belief}'s belief <span>(sample at ${at}; visited ${seen}/${CELLS} cells, ${(100 * seen / CELLS).toFixed(0)}%)</span>`;
      legend = "Grey: the robot's belief mean of &psi; per cell. <span class='swatch' style='background:#5f8fd9'></span>" +
               "blue tint: cells this robot has not visited (&zeta; = 0). Yellow: its r<sub>S</sub>; dashed cyan: its r<sub>C</sub>.";
    }
    $("belief-title").innerHTML = title;
    $("belief-legend").innerHTML = legend;
    beliefCanvas.dataset.belief = String(S.belief);
    beliefCanvas.dataset.sample = String(S.belief === "truth" ? -1 : beliefSample);
  }

  // ---- curves ----
  const PANEL_W = (CW - 20) / 2, ML = 46, MR = 20, MT = 24, MB = 30;
  const panels = [
    { x0: 0, title: "coverage", lines: [["coverage", "#2563eb", []]], ymax: 1 },
    { x0: PANEL_W + 20, title: "RMS error of \u03c8", lines: [["rms", "#dc2626", []], ["rms_bound", "#6b7280", [5, 4]]], ymax: 0 },
  ];
  if (M.task === "source_seeking") panels[0].lines.push(["found_fraction", "#059669", [2, 3]]);
  function scaleCurves() {
    panels[1].ymax = 0;
    for (const v of S_.rms || []) if (v != null) panels[1].ymax = Math.max(panels[1].ymax, v);
    for (const v of S_.rms_bound || []) if (v != null) panels[1].ymax = Math.max(panels[1].ymax, v);
    panels[1].ymax = panels[1].ymax > 0 ? panels[1].ymax * 1.08 : 1;
  }
  scaleCurves();
  const names = { coverage: "coverage", found_fraction: "found fraction", rms: "RMS", rms_bound: "central fusion (bound)" };
  function niceStep(span, n) {
    const raw = span / Math.max(1, n), mag = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * mag >= raw) return m * mag;
    return 10 * mag;
  }
  const tx = (p, t) => p.x0 + ML + (DURATION > 0 ? t / DURATION : 0) * (PANEL_W - ML - MR);
  const ty = (p, v) => MT + (1 - v / p.ymax) * (CH - MT - MB);
  const curvesStatic = document.createElement("canvas");
  const csCtx = setup(curvesStatic, CW, CH);
  function drawCurvesStatic() {
    const g = csCtx;
    g.fillStyle = "#fff"; g.fillRect(0, 0, CW, CH);
    g.font = "11px system-ui, sans-serif";
    for (const p of panels) {
      const x1 = p.x0 + ML, x2 = p.x0 + PANEL_W - MR, y1 = MT, y2 = CH - MB;
      g.strokeStyle = "#e5e7eb"; g.fillStyle = "#5e6878"; g.lineWidth = 1;
      const ys = niceStep(p.ymax, 4);
      g.textAlign = "right"; g.textBaseline = "middle";
      for (let v = 0; v <= p.ymax + 1e-9; v += ys) {
        const Y = Math.round(ty(p, v)) + 0.5;
        g.beginPath(); g.moveTo(x1, Y); g.lineTo(x2, Y); g.stroke();
        g.fillText(+v.toFixed(3) + "", x1 - 5, Y);
      }
      const xs = niceStep(Math.max(DURATION, 1e-6), 6);
      g.textAlign = "center"; g.textBaseline = "top";
      for (let t = 0; t <= DURATION + 1e-9; t += xs) {
        const X = Math.round(tx(p, t)) + 0.5;
        g.beginPath(); g.moveTo(X, y1); g.lineTo(X, y2); g.stroke();
        g.fillText(+t.toFixed(2) + "", X, y2 + 4);
      }
      g.fillText("time (s)", (x1 + x2) / 2, y2 + 16);
      g.strokeStyle = "#9ca3af"; g.strokeRect(x1 + 0.5, y1 + 0.5, x2 - x1, y2 - y1);
      g.textAlign = "left"; g.textBaseline = "alphabetic"; g.fillStyle = "#1d2430"; g.font = "600 12px system-ui, sans-serif";
      g.fillText(p.title, x1, MT - 9);
      let lx = x1 + g.measureText(p.title).width + 18;
      g.font = "11px system-ui, sans-serif";
      for (const [key, color, dash] of p.lines) {
        const ts = S_.time_s || [], vs = S_[key] || [];
        if (!vs.some((v) => v != null)) continue;
        g.save(); g.strokeStyle = color; g.lineWidth = 1.8; g.setLineDash(dash); g.beginPath();
        let pen = false;
        for (let k = 0; k < ts.length; k++) {
          if (vs[k] == null) { pen = false; continue; }
          const X = tx(p, ts[k]), Y = ty(p, vs[k]);
          if (pen) g.lineTo(X, Y); else { g.moveTo(X, Y); pen = true; }
        }
        g.stroke();
        g.beginPath(); g.moveTo(lx, MT - 13); g.lineTo(lx + 16, MT - 13); g.stroke(); g.restore();
        g.fillStyle = "#5e6878"; g.fillText(names[key], lx + 20, MT - 9);
        lx += 20 + g.measureText(names[key]).width + 14;
      }
    }
  }
  drawCurvesStatic();
  function valueAt(key, t) {
    const ts = S_.time_s || [], vs = S_[key] || [];
    const k = lastAtOrBefore(ts, t);
    return k >= 0 ? vs[k] : null;
  }
  function drawCurves() {
    const g = curvesCtx;
    g.drawImage(curvesStatic, 0, 0, CW, CH);
    for (const p of panels) {
      const X = tx(p, S.time);
      g.save(); g.strokeStyle = "#f59e0b"; g.lineWidth = 2; g.beginPath(); g.moveTo(X, MT); g.lineTo(X, CH - MB); g.stroke(); g.restore();
      const parts = [];
      for (const [key, color] of p.lines) {
        const v = valueAt(key, S.time);
        if (v == null) continue;
        g.beginPath(); g.arc(X, ty(p, v), 3.5, 0, 2 * Math.PI); g.fillStyle = color; g.fill();
        g.strokeStyle = "#fff"; g.lineWidth = 1.5; g.stroke();
        parts.push(`${key === "rms_bound" ? "bound" : key === "found_fraction" ? "found" : key} ${v.toFixed(3)}`);
      }
      g.font = "11px system-ui, sans-serif"; g.fillStyle = "#1d2430"; g.textAlign = "right"; g.textBaseline = "alphabetic";
      g.fillText(parts.join("   "), p.x0 + PANEL_W - MR, MT - 9);
      g.textAlign = "left";
    }
  }

  // ---- controls ----
  const beliefSelect = $("belief");
  for (let i = 0; i < N; i++) {
    const o = document.createElement("option"); o.value = String(i); o.textContent = "robot " + i; beliefSelect.appendChild(o);
  }
  beliefSelect.disabled = !HAS_BELIEFS;
  for (const name of Object.keys(S.toggles)) {
    const box = $("toggle-" + name);
    const unavailable = (name === "plans" || name === "goals") && !HAS_PLANS;
    box.checked = S.toggles[name];
    box.disabled = unavailable;
    if (unavailable) box.parentElement.classList.add("disabled");
    box.addEventListener("change", () => { S.toggles[name] = box.checked; render(); });
  }
  if (!HAS_BELIEFS) beliefSelect.parentElement.classList.add("disabled");
  const digits = M.dt_s < 0.1 ? 2 : 1;
  function drawView() {
    drawMap(); drawBelief(); drawCurves();
    $("map-title").textContent = `(t = ${S.time.toFixed(digits)} s, ${linkList.length} radio link${linkList.length === 1 ? "" : "s"})`;
  }
  function selectBelief(which) {
    const i = which === "truth" || which === null ? "truth" : Number(which);
    S.belief = i === "truth" || !(i >= 0 && i < N) || !HAS_BELIEFS ? "truth" : i;
    beliefSelect.value = String(S.belief);
    render();
  }
  function setToggle(name, on) {
    if (!(name in S.toggles)) throw new Error("no toggle " + name);
    const box = $("toggle-" + name);
    if (box.disabled) return;
    S.toggles[name] = !!on; box.checked = !!on; render();
  }
  beliefSelect.addEventListener("change", () => selectBelief(beliefSelect.value));
  function nearestRobot(ev) {
    const box = mapCanvas.getBoundingClientRect(), mx = ev.clientX - box.left, my = ev.clientY - box.top;
    let best = -1, bestD = Math.max(9, RADIUS_PX + 4);
    for (let i = 0; i < N; i++) {
      if (Number.isNaN(cur[2 * i])) continue;
      const d = Math.hypot(px(cur[2 * i]) - mx, py(cur[2 * i + 1]) - my);
      if (d <= bestD) { best = i; bestD = d; }
    }
    return best;
  }
  const tip = $("tip");
  mapCanvas.addEventListener("mousemove", (ev) => {
    const i = nearestRobot(ev);
    if (i < 0) { tip.hidden = true; mapCanvas.style.cursor = "crosshair"; return; }
    tip.textContent = `robot ${i} · (${cur[2 * i].toFixed(1)}, ${cur[2 * i + 1].toFixed(1)}) m` + (HAS_BELIEFS ? " · click: its belief" : "");
    tip.style.left = ev.clientX + 12 + "px"; tip.style.top = ev.clientY + 12 + "px"; tip.hidden = false;
    mapCanvas.style.cursor = HAS_BELIEFS ? "pointer" : "default";
  });
  mapCanvas.addEventListener("mouseleave", () => { tip.hidden = true; });
  mapCanvas.addEventListener("click", (ev) => { const i = nearestRobot(ev); if (i >= 0 && HAS_BELIEFS) selectBelief(i); });
"""

REPLAY_PLAYER = r"""
  // ---- playing ----
  function locate(t) {
    const k = Math.max(0, lastAtOrBefore(times, t));
    S.frame = k;
    const k2 = Math.min(F - 1, k + 1);
    const span = times[k2] - times[k];
    const a = span > 0 ? Math.min(1, Math.max(0, (t - times[k]) / span)) : 0;
    for (let i = 0; i < N; i++) {
      for (let d = 0; d < 2; d++) {
        const p = pos[(k * N + i) * 2 + d], q = pos[(k2 * N + i) * 2 + d];
        cur[2 * i + d] = Number.isNaN(q) || a === 0 ? p : Number.isNaN(p) ? q : p + (q - p) * a;
      }
    }
    planFrame = lastAtOrBefore(planTimes, t);
    beliefSample = lastAtOrBefore(beliefTimes, t);
  }
  const playButton = $("play"), speedSelect = $("speed"), slider = $("time"), clock = $("clock");
  slider.max = String(DURATION);
  function render() {
    drawView();
    slider.value = String(S.time);
    clock.textContent = `t = ${S.time.toFixed(digits)} / ${DURATION.toFixed(digits)} s`;
    playButton.innerHTML = S.playing ? "&#10074;&#10074; Pause" : "&#9654; Play";
    playButton.classList.toggle("playing", S.playing);
    S.renders++;
  }
  function setTime(t) {
    t = Math.min(DURATION, Math.max(0, Number(t) || 0));
    S.time = t; locate(t); render();
    return S.time;
  }
  let lastTick = null;
  function tick(now) {
    if (!S.playing) { lastTick = null; return; }
    if (lastTick !== null) {
      let t = S.time + (now - lastTick) / 1000 * S.speed;
      if (t >= DURATION) { t = DURATION; S.playing = false; }
      S.time = t; locate(t);
    }
    lastTick = now;
    render();
    if (S.playing) requestAnimationFrame(tick); else lastTick = null;
  }
  function play() {
    if (S.playing) return;
    if (S.time >= DURATION) setTime(0);
    S.playing = true; lastTick = null; render(); requestAnimationFrame(tick);
  }
  function pause() { S.playing = false; render(); }
  function setSpeed(x) {
    S.speed = Number(x) > 0 ? Number(x) : 1;
    if (![...speedSelect.options].some((o) => Number(o.value) === S.speed)) {
      const o = document.createElement("option"); o.value = String(S.speed); o.textContent = S.speed + "\u00d7"; speedSelect.appendChild(o);
    }
    speedSelect.value = [...speedSelect.options].find((o) => Number(o.value) === S.speed).value;
  }
  playButton.addEventListener("click", () => (S.playing ? pause() : play()));
  speedSelect.addEventListener("change", () => setSpeed(speedSelect.value));
  slider.addEventListener("input", () => setTime(Number(slider.value)));
  document.addEventListener("keydown", (e) => {
    if (e.target && (e.target.tagName === "SELECT" || e.target.tagName === "INPUT" && e.target.type !== "checkbox" && e.target.type !== "range")) return;
    if (e.code === "Space") { e.preventDefault(); S.playing ? pause() : play(); }
    else if (e.key === "ArrowRight" || e.key === "ArrowLeft") {
      e.preventDefault(); pause();
      const k = Math.max(0, Math.min(F - 1, lastAtOrBefore(times, S.time) + (e.key === "ArrowRight" ? 1 : -1)));
      setTime(times[k]);
    }
  });
  let dragging = false;
  function seekCurves(ev) {
    const box = curvesCanvas.getBoundingClientRect(), mx = ev.clientX - box.left;
    const p = mx > panels[1].x0 ? panels[1] : panels[0];
    const frac = (mx - p.x0 - ML) / (PANEL_W - ML - MR);
    setTime(frac * DURATION);
  }
  curvesCanvas.addEventListener("mousedown", (ev) => { dragging = true; seekCurves(ev); });
  window.addEventListener("mousemove", (ev) => { if (dragging) seekCurves(ev); });
  window.addEventListener("mouseup", () => { dragging = false; });

  setSpeed(M.speed);
  setTime(0);

  window.gbpswarmReplay = {
    ready: true,
    setTime, play, pause, setSpeed, setToggle, selectBelief,
    robotPixel: (i) => [px(cur[2 * i]), py(cur[2 * i + 1])],
    worldToPixel: (x, y) => [px(x), py(y)],
    geometry: () => ({ width: MAP, height: MAP, pad: PAD, scale: SCALE, size_m: D, dpr: DPR }),
    links: () => linkList.map((l) => l.slice()),
    state: () => ({
      time: S.time, frame: S.frame, playing: S.playing, speed: S.speed, toggles: Object.assign({}, S.toggles),
      belief: S.belief, belief_sample: beliefSample, plan_frame: planFrame, duration: DURATION, n_robots: N,
      has_replay: HAS_PLANS || HAS_BELIEFS, links: linkList.length, renders: S.renders,
    }),
  };
  document.body.dataset.ready = "1";
})().catch((err) => {
  const box = document.getElementById("error");
  box.textContent = "replay failed: " + (err && err.stack || err);
  box.hidden = false;
  document.body.dataset.ready = "error";
});
"""


SCRIPT = SCRIPT_START + REPLAY_DATA + VIEW_SCRIPT + REPLAY_PLAYER


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m sim.replay RUN_DIR", file=sys.stderr)
        return 2
    print(write_replay(args[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
