"""Write a run directory's recording as DIR/run.mcap, for Foxglove and other MCAP tools.

    gbpswarm export DIR                  # -> DIR/run.mcap
    from sim.view.export import write_mcap
    write_mcap("out/run")                # the same from Python

Messages are Foxglove's own schemas, protobuf-encoded, written by the foxglove-sdk package
(`pip install 'gbpswarm[export]'`): it ships those schemas and writes an MCAP file directly,
with no server, so the file's schemas are Foxglove's and none is kept here to drift from them.

Every channel is in the frame "world": x and y in metres over the D x D world, z up, 0 on the
ground. Log times (and each message's timestamp) are simulated time since the run's start.
Robots are listed by id; the run records positions only, so every orientation is the identity.
A robot without a position at a step (lost) is NaN in /robots/poses and has no transform.
A run without replay.npz (hybrid-pso) has no plans, goals or beliefs; one without field.npy, no
true field.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from transport.radio import pairs_within

try:
    import foxglove
    from foxglove import channels as fc
    from foxglove import messages as fm
except ImportError:  # an optional dependency: gbpswarm[export]
    foxglove = None

from ..field import cell_values
from .replay import belief_robots, read_run_directory, read_trajectories, scenario_meta

MCAP_NAME = "run.mcap"
FRAME = "world"
BELIEF_TOPIC = "/beliefs/robot_{robot}/psi"

# topic: (schema, what it holds); the help of `gbpswarm export` lists them.
CHANNELS = {
    "/tf": ("foxglove.FrameTransforms", "every step: world -> robot_<id>, each robot's frame"),
    "/robots/poses": ("foxglove.PosesInFrame", "every step: every robot's pose, poses[id]"),
    "/robots/bodies": ("foxglove.SceneUpdate", "once: a sphere of radius r_R and the id, following robot_<id>"),
    "/robots/plans": ("foxglove.SceneUpdate", "each replay frame: each robot's planned horizon, a line strip"),
    "/robots/goals": ("foxglove.SceneUpdate", "each replay frame: each robot's goal, a sphere"),
    "/radio/links": ("foxglove.SceneUpdate", "every step: a segment between each pair of robots within r_C"),
    "/field/truth": ("foxglove.Grid", "once: the true psi of every cell (the field's minimum over the cell)"),
    BELIEF_TOPIC.format(robot="<id>"): (
        "foxglove.Grid", "each belief sample of a robot the run kept: its psi and visited flag per cell"),
}

BODY_COLOUR = (0.35, 0.65, 1.0, 1.0)
LABEL_COLOUR = (1.0, 1.0, 1.0, 1.0)
PLAN_COLOUR = (1.0, 0.6, 0.1, 1.0)
GOAL_COLOUR = (1.0, 0.2, 0.2, 0.9)
LINK_COLOUR = (0.3, 0.9, 0.9, 0.8)
LINE_THICKNESS_M = 0.3
# The bytes of a cell in the grids (Foxglove's Grid reads any layout its fields describe).
BELIEF_CELL = np.dtype([("psi", "<f4"), ("visited", "u1")])
TRUTH_CELL = np.dtype([("psi", "<f4")])
NUMERIC_TYPES = {"float32": "Float32", "uint8": "Uint8"}


class ExportError(ValueError):
    """An export that cannot be written: the package it needs is missing, or run.mcap exists."""


def write_mcap(run_dir: str | Path, force: bool = False) -> Path:
    """Write run_dir/run.mcap (whole, then renamed) and return its path; an existing one is
    replaced only with `force`."""
    run_dir = Path(run_dir)
    out = run_dir / MCAP_NAME
    if out.exists() and not force:
        raise ExportError(f"{out} already exists; pass --force to replace it")
    if foxglove is None:
        raise ExportError("gbpswarm export needs the foxglove-sdk package: pip install 'gbpswarm[export]'")
    run = read_run(run_dir)
    partial = out.with_name(out.name + ".partial")
    context = foxglove.Context()
    with foxglove.open_mcap(partial, allow_overwrite=True, context=context) as writer:
        writer.write_metadata("gbpswarm", {key: str(value) for key, value in run["meta"].items()})
        _write_messages(run, context)
    os.replace(partial, out)
    return out


# --- reading a run directory -------------------------------------------------------------------


def read_run(run_dir: Path) -> dict:
    """What the export writes, from a run directory (`sim.view.replay.read_run_directory`): meta
    (`sim.view.replay.scenario_meta`), times (T,), positions (T, n, 2), truth (side, side) or None,
    and replay.npz's arrays or None."""
    return read_run_directory(run_dir, _read_run, "exported")


def _read_run(run_dir: Path) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    meta = scenario_meta(summary, run_dir.name)
    n_hint = int(summary.get("scenario", {}).get("robots", {}).get("count", 0))
    times, positions = read_trajectories(run_dir / "trajectories.csv", n_hint)
    field_path, replay_path = run_dir / "field.npy", run_dir / "replay.npz"
    truth = cell_values(np.load(field_path), meta["size_m"], meta["cell_m"]) if field_path.is_file() else None
    replay = None
    if replay_path.is_file():
        with np.load(replay_path) as arrays:
            replay = dict(arrays)
    meta["n_robots"] = positions.shape[1]
    return {"meta": meta, "times": times, "positions": positions, "truth": truth, "replay": replay}


def plan_frames(replay: dict | None, n_robots: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times (F,), plans (F, n, H, 2), goals (F, n, 2)) of replay.npz; none if it has none."""
    plans = None if replay is None else replay.get("plans")
    if (
        plans is None or plans.ndim != 4 or plans.shape[0] == 0 or plans.shape[1] != n_robots
        or replay["goals"].shape != (*plans.shape[:2], 2) or len(replay["frame_time_s"]) != plans.shape[0]
    ):
        return np.zeros(0), np.zeros((0, n_robots, 0, 2)), np.zeros((0, n_robots, 2))
    return np.asarray(replay["frame_time_s"], dtype=np.float64), plans, replay["goals"]


def belief_samples(replay: dict | None, n_robots: int, cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(times (S,), kept robot ids (K,), psi (S, K, cells) float32, visited (S, K, cells)) of
    replay.npz; none if it holds no beliefs of that shape."""
    kept = np.zeros(0, dtype=np.int64) if replay is None else belief_robots(replay, n_robots)
    psi = None if replay is None else replay.get("psi_uint8")
    seen = None if replay is None else replay.get("visited")
    if (
        not kept.size or psi is None or seen is None or psi.ndim != 3 or psi.shape[0] == 0
        or psi.shape[1:] != (kept.size, cells) or seen.shape != psi.shape or len(replay["belief_time_s"]) != psi.shape[0]
    ):
        return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 0, cells), np.float32), np.zeros((0, 0, cells), bool)
    times = np.asarray(replay["belief_time_s"], dtype=np.float64)
    return times, kept, (psi / np.float32(255)).astype(np.float32), seen.astype(bool)


def radio_links(positions: np.ndarray, comm_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The pairs (i < j) of robots within comm_radius_m of each other, by the radio's own range
    rule (transport.radio.pairs_within); a robot without a position has none."""
    present = np.flatnonzero(np.isfinite(positions).all(axis=1))
    centre, point = pairs_within(positions[present], positions[present], comm_radius_m)
    below = centre < point
    return present[centre[below]], present[point[below]]


# --- writing the messages ----------------------------------------------------------------------


def nanoseconds(times_s) -> np.ndarray:
    """Seconds as whole nanoseconds, MCAP's log time."""
    return np.round(np.asarray(times_s, dtype=np.float64) * 1e9).astype(np.int64)


def _write_messages(run: dict, context) -> None:
    """Every channel's messages in order of log time: at each step its transforms, poses and
    links, then the replay frames and belief samples recorded since the step before."""
    meta, positions = run["meta"], run["positions"]
    n_robots, radius = positions.shape[1], meta["robot_radius_m"]
    frame_times, plans, goals = plan_frames(run["replay"], n_robots)
    belief_times, kept, psi, visited = belief_samples(run["replay"], n_robots, meta["side"] ** 2)
    step_ns, frame_ns, belief_ns = nanoseconds(run["times"]), nanoseconds(frame_times), nanoseconds(belief_times)
    robots = [f"robot_{robot}" for robot in range(n_robots)]
    beliefs = np.empty(psi.shape, dtype=BELIEF_CELL)
    beliefs["psi"], beliefs["visited"] = psi, visited

    tf = fc.FrameTransformsChannel("/tf", context=context)
    poses = fc.PosesInFrameChannel("/robots/poses", context=context)
    links = fc.SceneUpdateChannel("/radio/links", context=context)
    if len(frame_ns):
        plan_channel = fc.SceneUpdateChannel("/robots/plans", context=context)
        goal_channel = fc.SceneUpdateChannel("/robots/goals", context=context)
    belief_channels = [fc.GridChannel(BELIEF_TOPIC.format(robot=robot), context=context) for robot in kept.tolist()]

    start = int(step_ns[0])
    fc.SceneUpdateChannel("/robots/bodies", context=context).log(_bodies(start, robots, radius), log_time=start)
    if run["truth"] is not None:
        truth = np.empty(run["truth"].size, dtype=TRUTH_CELL)
        truth["psi"] = run["truth"].reshape(-1)
        fc.GridChannel("/field/truth", context=context).log(_grid(start, meta, truth), log_time=start)
    frame = sample = 0
    for step, ns in enumerate(step_ns.tolist()):
        here = positions[step]
        tf.log(_transforms(ns, here, robots), log_time=ns)
        poses.log(fm.PosesInFrame(timestamp=_stamp(ns), frame_id=FRAME, poses=[_pose(x, y) for x, y in here.tolist()]), log_time=ns)
        links.log(_links(ns, here, meta["comm_radius_m"]), log_time=ns)
        while frame < len(frame_ns) and frame_ns[frame] <= ns:
            at = int(frame_ns[frame])
            plan_channel.log(_plans(at, plans[frame], robots), log_time=at)
            goal_channel.log(_goals(at, goals[frame], robots, radius), log_time=at)
            frame += 1
        while sample < len(belief_ns) and belief_ns[sample] <= ns:
            at = int(belief_ns[sample])
            for channel, cells in zip(belief_channels, beliefs[sample]):
                channel.log(_grid(at, meta, cells), log_time=at)
            sample += 1


def _stamp(ns: int):
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _pose(x: float, y: float, z: float = 0.0):
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _points(xy: np.ndarray) -> list:
    return [fm.Point3(x=x, y=y, z=0.0) for x, y in xy.tolist()]


def _colour(rgba: tuple[float, float, float, float]):
    return fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _sphere(x: float, y: float, diameter: float, rgba):
    return fm.SpherePrimitive(pose=_pose(x, y), size=fm.Vector3(x=diameter, y=diameter, z=diameter), color=_colour(rgba))


def _replace_all():
    """A SceneUpdate's deletions that clear the topic's entities before its own are added."""
    return [fm.SceneEntityDeletion(type=fm.SceneEntityDeletionType.All)]


def _transforms(ns: int, positions: np.ndarray, robots: list[str]):
    present = np.isfinite(positions).all(axis=1)
    return fm.FrameTransforms(transforms=[
        fm.FrameTransform(timestamp=_stamp(ns), parent_frame_id=FRAME, child_frame_id=robots[robot],
                          translation=fm.Vector3(x=x, y=y, z=0.0), rotation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        for robot, (x, y) in zip(np.flatnonzero(present).tolist(), positions[present].tolist())
    ])


def _bodies(ns: int, robots: list[str], radius: float):
    """Each robot as a sphere of radius r_R with its id above, in its own frame (frame-locked),
    so that the transforms of /tf move them."""
    return fm.SceneUpdate(entities=[
        fm.SceneEntity(
            timestamp=_stamp(ns), frame_id=name, id=name, frame_locked=True,
            spheres=[_sphere(0.0, 0.0, 2 * radius, BODY_COLOUR)],
            texts=[fm.TextPrimitive(pose=_pose(0.0, 0.0, 2 * radius), billboard=True, font_size=14.0, scale_invariant=True,
                                    color=_colour(LABEL_COLOUR), text=str(robot))],
        )
        for robot, name in enumerate(robots)
    ])


def _links(ns: int, positions: np.ndarray, comm_radius_m: float):
    first, second = radio_links(positions, comm_radius_m)
    ends = np.stack([positions[first], positions[second]], axis=1).reshape(-1, 2)
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=_stamp(ns), frame_id=FRAME, id="links",
        lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=LINE_THICKNESS_M, points=_points(ends),
                                color=_colour(LINK_COLOUR))],
    )])


def _plans(ns: int, plans: np.ndarray, robots: list[str]):
    """A line strip per robot that reported a whole horizon; the frame before is cleared."""
    planned = np.flatnonzero(np.isfinite(plans).all(axis=(1, 2))).tolist()
    return fm.SceneUpdate(deletions=_replace_all(), entities=[
        fm.SceneEntity(timestamp=_stamp(ns), frame_id=FRAME, id=robots[robot], lines=[fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip, thickness=LINE_THICKNESS_M, points=_points(plans[robot]),
            color=_colour(PLAN_COLOUR),
        )])
        for robot in planned
    ])


def _goals(ns: int, goals: np.ndarray, robots: list[str], radius: float):
    """A sphere per robot that reported a goal; the frame before is cleared."""
    aimed = np.flatnonzero(np.isfinite(goals).all(axis=1)).tolist()
    return fm.SceneUpdate(deletions=_replace_all(), entities=[
        fm.SceneEntity(timestamp=_stamp(ns), frame_id=FRAME, id=robots[robot],
                       spheres=[_sphere(float(goals[robot, 0]), float(goals[robot, 1]), 2 * radius, GOAL_COLOUR)])
        for robot in aimed
    ])


def _grid(ns: int, meta: dict, cells: np.ndarray):
    """The world's cells as a grid from its corner (0, 0): cell (row, col) = cells[row * side +
    col], row along y; one field per field of the structured array `cells`."""
    side, cell_m, size = meta["side"], meta["cell_m"], cells.dtype.itemsize
    fields = [
        fm.PackedElementField(name=name, offset=offset, type=getattr(fm.PackedElementFieldNumericType, NUMERIC_TYPES[dtype.name]))
        for name, (dtype, offset) in cells.dtype.fields.items()
    ]
    return fm.Grid(timestamp=_stamp(ns), frame_id=FRAME, pose=_pose(0.0, 0.0), column_count=side,
                   cell_size=fm.Vector2(x=cell_m, y=cell_m), row_stride=side * size, cell_stride=size, fields=fields,
                   data=np.ascontiguousarray(cells).tobytes())
