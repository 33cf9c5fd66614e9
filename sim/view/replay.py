"""Write a run directory's replay page: one self-contained HTML file that plays the run.

`gbpswarm run SCENARIO --out DIR` leaves DIR/{summary.json, trajectories.csv, timeseries.csv,
field.npy, replay.npz}; `write_replay(DIR)` reads them and writes DIR/replay.html:

    from sim.view.replay import write_replay
    write_replay("out/run")              # -> Path("out/run/replay.html")
    python -m sim.view.replay out/run         # the same from a shell

The page's HTML and JavaScript are files in sim/view/page (page_asset), put together here. The page
needs no network and loads nothing: every number is embedded in the file (gzip-compressed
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

Beliefs are those of the robots the run kept (`run.replay_robots`, sim.run.settings.replay_robot_ids:
every robot up to that many, else that many spread over the ids), named by replay.npz's
"belief_robots"; a replay.npz without it (written before robots were kept) holds every robot's.
The belief selector lists the kept robots; selecting another (a click on the map, or the test
hook) shows a note that its belief is not kept, not a map.

What is embedded, and how it stays small (a 1000 s, 20-robot, 400-cell run gives about 1 MB):
- positions: float32 at every recorded step, or at most MAX_FRAMES frames evenly chosen (first
  and last included) for long runs, exact at those frames; the page interpolates linearly
  between frames;
- the field downsampled to at most MAX_FIELD_PX pixels a side, 8-bit grey;
- plans and goals: uint16 positions quantised over [-D/4, 5D/4] (D / 43690 resolution; 65535 =
  not reported), at most PLAN_VALUES_MAX values (frames dropped evenly beyond that);
- beliefs: of the kept robots only, psi as the run stored it (uint8 of psi * 255) and visited
  flags, (samples, kept robots, cells) with a robot at its row of meta.belief_robots,
  delta-coded in time, at most BELIEF_VALUES_MAX kept-robot-cells in all (samples dropped
  evenly beyond that).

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
                              plan_frame, duration, n_robots, has_replay, links, renders,
                              belief_robots, belief_kept},
    }

`belief` is "truth" or the selected robot's id (any robot's, kept or not); `belief_robots` the
ids of the kept robots, ascending ([] if the run kept none); `belief_kept` whether the selected
robot's belief is kept (false for the truth).

`toggles` has the keys paths, plans, goals, links, comm (r_C circles), sensor (r_S circles).
The controls are #play, #speed, #time, #toggle-<name> checkboxes and #belief; the map canvas
#map carries data-time and data-frame, the belief canvas #belief-map data-belief, data-sample
(the belief sample shown, -1 for the truth or a robot whose belief is not kept) and data-kept
("1" a kept robot's belief, "0" the note for a robot not kept, "" the truth).

The live page of `gbpswarm watch` (sim.view.watch) is this page with the same view (VIEW_SCRIPT: the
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
from typing import Callable, TypeVar

import numpy as np

from ..field import cell_values, to_u8

T = TypeVar("T")
MAX_FRAMES = 2000
MAX_FIELD_PX = 500
PLAN_VALUES_MAX = 1_500_000
BELIEF_VALUES_MAX = 10_000_000
SPEEDS = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
NAN_U16 = 65535
PAGE_DIR = Path(__file__).resolve().parent / "page"


def page_asset(name: str) -> str:
    """A file of the page (HTML or JavaScript) from sim/view/page, where the package ships them."""
    return (PAGE_DIR / name).read_text(encoding="utf-8")


PAGE = page_asset("page.html")
PLAYER = page_asset("replay_controls.html")
SCRIPT_START = page_asset("start.js")
REPLAY_DATA = page_asset("replay_data.js")
VIEW_SCRIPT = page_asset("view.js")
REPLAY_PLAYER = page_asset("replay_player.js")
SCRIPT = SCRIPT_START + REPLAY_DATA + VIEW_SCRIPT + REPLAY_PLAYER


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


def read_run_directory(run_dir: Path, read: Callable[[Path], T], doing: str) -> T:
    """`read(run_dir)` of a directory `gbpswarm run --out` wrote: its summary.json and
    trajectories.csv must be there, and a file that is truncated or not gbpswarm's raises
    ReplayError saying what to do; `doing` ("replayed", "exported") names the job."""
    for name in ("summary.json", "trajectories.csv"):
        if not (run_dir / name).is_file():
            raise ReplayError(f"{run_dir / name} is missing: {run_dir} holds no run; make one with `gbpswarm run SCENARIO --out {run_dir}`")
    try:
        return read(run_dir)
    except (OSError, EOFError, ValueError, KeyError, IndexError, TypeError, zipfile.BadZipFile) as error:
        raise ReplayError(
            f"{run_dir} cannot be {doing}, a file of it is truncated or not gbpswarm's ({type(error).__name__}: {error});"
            f" write the run again with `gbpswarm run SCENARIO --out {run_dir} --force`"
        ) from None


def replay_data(run_dir: Path) -> dict:
    """Everything the page needs, as a JSON-able dict with compact base64 arrays."""
    return read_run_directory(run_dir, _replay_data, "replayed")


def _replay_data(run_dir: Path) -> dict:
    summary_path, trajectories_path = run_dir / "summary.json", run_dir / "trajectories.csv"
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
    # the robots whose beliefs the page holds, ascending (None: no replay.npz, no beliefs)
    meta["belief_robots"] = data["replay"]["belief_robots"] if data["replay"] else None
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
    """Plans, goals and beliefs of replay.npz, subsampled to the budgets and packed. The beliefs
    are those of the robots replay.npz keeps ("belief_robots", ascending ids; a replay.npz
    without it, from before robots were kept, holds every robot's): "psi" and "visited" are
    (samples, kept robots, cells), a robot's at its row in "belief_robots"."""
    out: dict = {"plan_times": None, "horizon": 0, "belief_times": None, "belief_robots": None}
    plans = replay.get("plans")
    if plans is not None and plans.ndim == 4 and plans.shape[0] > 0 and plans.shape[1] == n_robots:
        n_frames, _, horizon, _ = plans.shape
        keep = subsample(n_frames, max(2, PLAN_VALUES_MAX // max(1, n_robots * horizon * 2)))
        out["plan_times"] = pack(np.asarray(replay["frame_time_s"], dtype="<f8")[keep])
        out["horizon"] = int(horizon)
        out["plans"] = pack(quantise(plans[keep], size_m))
        out["goals"] = pack(quantise(replay["goals"][keep], size_m))
    kept = belief_robots(replay, n_robots)
    psi, seen = replay.get("psi_uint8"), replay.get("visited")
    shape = (kept.size, cells)
    if (
        kept.size and psi is not None and seen is not None and psi.ndim == 3 and psi.shape[0] > 0
        and psi.shape[1:] == shape and seen.shape == psi.shape and len(replay["belief_time_s"]) == psi.shape[0]
    ):
        keep = subsample(psi.shape[0], max(2, BELIEF_VALUES_MAX // max(1, kept.size * cells)))
        out["belief_times"] = pack(np.asarray(replay["belief_time_s"], dtype="<f8")[keep])
        out["belief_robots"] = kept.tolist()
        out["psi"] = pack(delta_in_time(psi[keep].astype(np.uint8)))
        out["visited"] = pack(delta_in_time(seen[keep].astype(np.uint8)))
    elif "belief_robots" in replay and kept.size == 0:
        out["belief_robots"] = []  # the run kept no robot's beliefs (run.replay_robots = 0)
    if out["plan_times"] is None and out["belief_times"] is None:
        return None
    out["quant_lo"], out["quant_step"] = quant_range(size_m)
    return out


def belief_robots(replay: dict, n_robots: int) -> np.ndarray:
    """The ids of the robots whose beliefs replay.npz keeps, ascending: its "belief_robots", or
    every robot for a replay.npz without it (one written before robots were kept, whose beliefs
    are all n robots'); none if they are not distinct ascending ids of the run's robots."""
    if "belief_robots" not in replay:
        psi = replay.get("psi_uint8")
        count = psi.shape[1] if psi is not None and psi.ndim == 3 else 0
        return np.arange(count if count == n_robots else 0, dtype=np.int64)
    ids = np.asarray(replay["belief_robots"])
    if ids.ndim != 1 or ids.dtype.kind not in "iu":
        return np.zeros(0, dtype=np.int64)
    ids = ids.astype(np.int64)
    if ids.size and (ids[0] < 0 or ids[-1] >= n_robots or (np.diff(ids) <= 0).any()):
        return np.zeros(0, dtype=np.int64)
    return ids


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




def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m sim.view.replay RUN_DIR", file=sys.stderr)
        return 2
    print(write_replay(args[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
