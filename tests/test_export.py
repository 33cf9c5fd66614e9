"""`gbpswarm export`: a real run's directory written as run.mcap and read back with the mcap reader."""

from __future__ import annotations

import csv
import json
from collections import defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from sim.cli import main

ROBOTS = 3
KEPT = 2  # run.replay_robots: the beliefs of robots 0 and 2 (spread over the ids)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A 3 s demo run of three robots, two of them with their beliefs kept, exported; its
    directory and run.mcap's channels, schemas and decoded messages in order of log time."""
    run_dir = tmp_path_factory.mktemp("export") / "run"
    assert main(["run", "demo", "--transport", "memory", "--duration", "3", "--robots", str(ROBOTS),
                 "--set", f"run.replay_robots={KEPT}", "--out", str(run_dir), "--quiet"]) == 0
    assert main(["export", str(run_dir)]) == 0
    messages = defaultdict(list)
    with (run_dir / "run.mcap").open("rb") as file:
        reader = make_reader(file, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {channel.topic: summary.schemas[channel.schema_id].name for channel in summary.channels.values()}
        encodings = {channel.message_encoding for channel in summary.channels.values()}
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            messages[channel.topic].append((message.log_time, decoded))
    return run_dir, schemas, encodings, messages


def trajectory_rows(run_dir):
    with (run_dir / "trajectories.csv").open(newline="") as file:
        return [(float(row["time_s"]), int(row["robot"]), float(row["x_m"]), float(row["y_m"])) for row in csv.DictReader(file)]


def test_the_channels_are_foxgloves_schemas_in_protobuf(exported):
    run_dir, schemas, encodings, _ = exported
    assert schemas == {
        "/tf": "foxglove.FrameTransforms",
        "/robots/poses": "foxglove.PosesInFrame",
        "/robots/bodies": "foxglove.SceneUpdate",
        "/robots/plans": "foxglove.SceneUpdate",
        "/robots/goals": "foxglove.SceneUpdate",
        "/radio/links": "foxglove.SceneUpdate",
        "/field/truth": "foxglove.Grid",
        "/beliefs/robot_0/psi": "foxglove.Grid",
        "/beliefs/robot_2/psi": "foxglove.Grid",
    }
    assert encodings == {"protobuf"}


def test_every_step_has_every_robots_pose_transform_and_links(exported):
    run_dir, _, _, messages = exported
    rows = trajectory_rows(run_dir)
    steps = len(rows) // ROBOTS
    assert len(rows) == steps * ROBOTS and steps == 31
    for topic in ("/tf", "/robots/poses", "/radio/links"):
        assert len(messages[topic]) == steps, topic
    assert all(len(poses.poses) == ROBOTS for _, poses in messages["/robots/poses"])
    assert all(len(tf.transforms) == ROBOTS for _, tf in messages["/tf"])
    with np.load(run_dir / "replay.npz") as replay:
        frames, samples = len(replay["frame_time_s"]), len(replay["belief_time_s"])
    assert frames > 1 and samples > 1
    assert len(messages["/robots/plans"]) == len(messages["/robots/goals"]) == frames
    assert len(messages["/beliefs/robot_0/psi"]) == len(messages["/beliefs/robot_2/psi"]) == samples
    assert len(messages["/robots/bodies"]) == len(messages["/field/truth"]) == 1


def test_a_pose_is_a_row_of_trajectories_csv_exactly(exported):
    run_dir, _, _, messages = exported
    time_s, robot, x, y = trajectory_rows(run_dir)[17 * ROBOTS + 1]
    log_time, poses = messages["/robots/poses"][17]
    assert log_time == round(time_s * 1e9)
    assert (poses.poses[robot].position.x, poses.poses[robot].position.y, poses.poses[robot].position.z) == (x, y, 0.0)
    transform = next(t for t in messages["/tf"][17][1].transforms if t.child_frame_id == f"robot_{robot}")
    assert (transform.parent_frame_id, transform.translation.x, transform.translation.y) == ("world", x, y)


def test_the_grids_cover_the_worlds_cells(exported):
    run_dir, _, _, messages = exported
    world = json.loads((run_dir / "summary.json").read_text())["scenario"]["world"]
    side = round(world["size_m"] / world["cell_m"])
    for topic in ("/field/truth", "/beliefs/robot_0/psi", "/beliefs/robot_2/psi"):
        for _, grid in messages[topic]:
            assert grid.column_count == side and len(grid.data) == side * grid.row_stride, topic
            assert (grid.cell_size.x, grid.cell_size.y) == (world["cell_m"], world["cell_m"])
    with np.load(run_dir / "replay.npz") as replay:
        psi_levels = replay["psi_uint8"][-1, 1]  # robot 2's row
    last = messages["/beliefs/robot_2/psi"][-1][1]
    cells = np.frombuffer(last.data, dtype=[("psi", "<f4"), ("visited", "u1")])
    assert [(f.name, f.offset) for f in last.fields] == [("psi", 0), ("visited", 4)]
    np.testing.assert_array_equal(cells["psi"], (psi_levels / np.float32(255)).astype(np.float32))


def test_log_times_follow_the_simulated_time(exported):
    run_dir, _, _, messages = exported
    step_times = sorted({row[0] for row in trajectory_rows(run_dir)})
    assert [log_time for log_time, _ in messages["/robots/poses"]] == [round(t * 1e9) for t in step_times]
    with np.load(run_dir / "replay.npz") as replay:
        belief_ns = np.round(replay["belief_time_s"] * 1e9).astype(np.int64).tolist()
    assert [log_time for log_time, _ in messages["/beliefs/robot_0/psi"]] == belief_ns
    for topic, stamped in messages.items():
        log_times = [log_time for log_time, _ in stamped]
        assert log_times == sorted(set(log_times)), topic  # strictly increasing


def test_a_directory_without_a_run_exits_2_naming_the_file_and_the_command(tmp_path, capsys):
    assert main(["export", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "summary.json") in err and "gbpswarm run SCENARIO --out" in err
    assert not (tmp_path / "run.mcap").exists()


def test_an_existing_run_mcap_is_replaced_only_with_force(exported, capsys):
    run_dir = exported[0]
    mcap = run_dir / "run.mcap"
    before = mcap.read_bytes()
    mcap.write_bytes(b"mine")
    try:
        assert main(["export", str(run_dir)]) == 2
        assert "--force" in capsys.readouterr().err and mcap.read_bytes() == b"mine"
        assert main(["export", str(run_dir), "--force"]) == 0
        printed = capsys.readouterr().out
        assert str(mcap) in printed and f"{mcap.stat().st_size:,} bytes" in printed
        assert mcap.read_bytes() == before  # the export is deterministic
    finally:
        mcap.write_bytes(before)
