"""Whole runs: determinism, outputs, stopping when the source is found, fields from files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim.run.summary import comparable
from sim.run.runner import run_scenario
from sim.scenario import ScenarioError

SUMMARY_KEYS = {
    "scenario", "seed", "n_robots", "formation", "comm_radius_m", "alpha", "duration_s",
    "coverage_time_s", "completion_time_s", "coverage_final", "rms_final", "collisions",
    "min_separation_m", "wall_time_s", "sim_speed", "messages_sent", "bytes_sent",
    "deliveries", "deliveries_dropped", "messages_withheld", "messages_rejected", "rms_bound_final", "rms_ratio_final",
}


def test_same_seed_gives_identical_results_and_another_seed_does_not(tiny_scenario, tmp_path):
    first = run_scenario(tiny_scenario())
    second = run_scenario(tiny_scenario())
    other = run_scenario(tiny_scenario(**{"scenario.seed": 4}))
    first.write(tmp_path / "a")
    second.write(tmp_path / "b")
    assert comparable(first.summary) == comparable(second.summary)
    assert (tmp_path / "a/trajectories.csv").read_bytes() == (tmp_path / "b/trajectories.csv").read_bytes()
    assert (tmp_path / "a/timeseries.csv").read_bytes() == (tmp_path / "b/timeseries.csv").read_bytes()
    assert not np.array_equal(first.trajectories, other.trajectories)


def test_outputs_hold_what_the_issue_asks(tiny_scenario, tmp_path):
    result = run_scenario(tiny_scenario())
    result.write(tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["n_robots"] == 4 and summary["duration_s"] == 3.0 and summary["complete"] is True
    assert summary["messages_sent"] > 0 and summary["bytes_sent"] > summary["messages_sent"]
    assert summary["messages_rejected"] == 0 and summary["non_finite_messages"] == 0
    header, *rows = (tmp_path / "timeseries.csv").read_text().splitlines()
    assert header == "time_s,coverage,rms,found_fraction,rms_bound,swarm_coverage" and len(rows) == 4
    coverage = [float(row.split(",")[1]) for row in rows]
    assert coverage[0] == 0.0 and coverage[-1] > 0.0 and coverage == sorted(coverage)
    lines = (tmp_path / "trajectories.csv").read_text().splitlines()
    assert lines[0] == "time_s,robot,x_m,y_m" and len(lines) == 1 + 31 * 4


def test_source_seeking_stops_once_every_robot_knows_the_source(tiny_scenario):
    scenario = tiny_scenario(**{
        "scenario.task": "source_seeking", "information.sigma_psi": 0.01, "goal.sigma_signal": 0.5,
        "world.size_m": 40.0, "radio.comm_radius_m": 60.0, "run.duration_s": 120.0,
    })
    result = run_scenario(scenario)
    completion = result.summary["completion_time_s"]
    assert completion is not None
    assert result.summary["duration_s"] == completion < 120.0
    assert result.timeseries[-1].found_fraction == 1.0


def test_a_field_from_a_png_file(tiny_scenario, tmp_path):
    from PIL import Image

    image = np.full((60, 60), 200, dtype=np.uint8)
    image[:30, :30] = 0
    path = tmp_path / "field.png"
    Image.fromarray(image).save(path)
    result = run_scenario(tiny_scenario(**{"world.field": str(path), "run.duration_s": 2.0}))
    assert result.summary["scenario"]["world"]["field"] == str(path)
    assert 0.0 < result.summary["rms_final"] < 1.0


def test_results_do_not_depend_on_how_robots_are_spread_over_hosts(tiny_scenario):
    one = run_scenario(tiny_scenario())
    three = run_scenario(tiny_scenario(), hosts=3)
    assert comparable(one.summary) == comparable(three.summary)
    np.testing.assert_array_equal(one.trajectories, three.trajectories)


def test_realtime_clock_follows_the_wall_clock(tiny_scenario):
    scenario = tiny_scenario(**{"run.duration_s": 2.0, "robots.count": 2})
    result = run_scenario(scenario, realtime_speed=4.0)
    assert result.summary["duration_s"] == 2.0
    assert result.summary["wall_time_s"] >= 2.0 / 4.0
    assert result.summary["coverage_final"] > 0.0 and result.summary["messages_sent"] > 0


def test_central_fusion_bounds_the_swarm_from_below(tiny_scenario):
    result = run_scenario(tiny_scenario(**{"run.duration_s": 6.0}))
    summary = result.summary
    assert 0.0 < summary["rms_bound_final"] <= summary["rms_final"]
    assert summary["rms_ratio_final"] >= 1.0
    assert all(s.rms_bound <= s.rms + 1e-9 for s in result.timeseries)


def test_dropped_deliveries_are_counted_in_the_unit_of_deliveries(tiny_scenario):
    """With a quarter of messages lost, a quarter of the deliveries (a message to a robot in
    range) are dropped; messages sent count one per robot, layer and round, and under alpha the
    messages failing robots did not send are withheld, not dropped."""
    summary = run_scenario(tiny_scenario(**{"faults.drop": 0.25})).summary
    attempted = summary["deliveries"] + summary["deliveries_dropped"]
    assert attempted > 1000 and abs(summary["deliveries_dropped"] / attempted - 0.25) < 0.03
    assert summary["messages_withheld"] == 0
    failing = run_scenario(tiny_scenario(**{"faults.alpha": 0.5})).summary
    assert failing["messages_withheld"] > 0 and failing["deliveries_dropped"] == 0
    steps = round(3.0 / 0.1)
    assert failing["messages_sent"] == 4 * 5 * steps + 4 * 5 * (2 * 3) - failing["messages_withheld"]


def test_a_faulty_lockstep_run_is_repeatable_and_transport_independent(tiny_scenario):
    scenario = tiny_scenario(**{"faults.drop": 0.3, "faults.partition_split": 2, "faults.partition_end_s": 1.5})
    once, again, spread = run_scenario(scenario), run_scenario(scenario), run_scenario(scenario, hosts=2)
    assert once.summary["deliveries_dropped"] > 0
    assert comparable(once.summary) == comparable(again.summary) == comparable(spread.summary)
    np.testing.assert_array_equal(once.trajectories, spread.trajectories)
    clean = run_scenario(tiny_scenario())
    assert not np.array_equal(clean.trajectories, once.trajectories) or clean.summary["rms_final"] != once.summary["rms_final"]


def test_a_crashed_robot_stops_then_restarts_reset_and_catches_up(tiny_scenario):
    crash = {"faults.crash_robots": "1", "faults.crash_at_s": 1.0, "faults.restart_after_s": 1.0, "run.duration_s": 5.0}
    crashed, spread = run_scenario(tiny_scenario(**crash)), run_scenario(tiny_scenario(**crash), hosts=2)
    clean = run_scenario(tiny_scenario(**{"run.duration_s": 5.0}))
    assert comparable(crashed.summary) == comparable(spread.summary)
    assert crashed.summary["messages_sent"] < clean.summary["messages_sent"]
    down = crashed.trajectories[11:21, 1]
    assert np.all(down == down[0]), "a crashed robot moved"
    assert not np.array_equal(crashed.trajectories[25:, 1], crashed.trajectories[21, 1]), "it never moved again"
    never = run_scenario(tiny_scenario(**{**crash, "faults.restart_after_s": 0.0}))
    assert np.all(never.trajectories[11:, 1] == never.trajectories[11, 1])
    assert never.summary["duration_s"] == 5.0


def test_run_names_are_one_key_chunk_whatever_the_scenario_name(tiny_scenario):
    from sim.run.runner import new_run_name
    from transport.keys import robot_key, robot_messages, matches

    name = new_run_name(tiny_scenario(**{"scenario.name": "my run/*v2 é"}))
    assert "/" not in name and "*" not in name and " " not in name
    assert matches(robot_messages(name), robot_key(name, 1, "goal"))
    assert name != new_run_name(tiny_scenario())


def test_the_central_bound_counts_what_failing_robots_measure(tiny_scenario):
    """Under alpha = 1 every robot still senses, so the bound must fall from the prior's RMS."""
    result = run_scenario(tiny_scenario(**{"faults.alpha": 1.0, "run.duration_s": 3.0}))
    first, last = result.timeseries[0], result.timeseries[-1]
    assert last.rms_bound < first.rms_bound


def test_a_robots_first_report_of_a_step_stands_and_a_step_never_reported_ends_the_run(tiny_scenario):
    """On an open hub a forged report of robot 0 can come first: it stands, and cannot take the
    other robots' reports of that step with it when the real one comes. When every host has sent
    its last report and a step is still missing, the run ends there instead of waiting for ever."""
    import asyncio
    import time

    from sim.run.recorder import Recorder
    from transport.codec import encode_record
    from transport.keys import telemetry_key
    from transport.memory import MemoryHub, MemoryTransport

    scenario = tiny_scenario()
    hub = MemoryHub()
    recorder = Recorder(scenario, MemoryTransport(hub), "run")
    host = MemoryTransport(hub)
    counters = {"messages_sent": 0, "bytes_sent": 0, "deliveries": 0, "deliveries_dropped": 0, "messages_withheld": 0,
                "non_finite_messages": 0, "bytes_sent_by_layer": {}, "clock_rounds": 0, "late_rounds": 0, "waited_rounds": 0, "longest_late_s": 0.0,
                "longest_lead_s": 0.0}
    records = [
        {"host": 0, "step": -1, "robots": np.arange(4), "positions": np.full((4, 2), 30.0), "visited_cells": np.zeros(4, dtype=np.int64),
         "squared_error": np.ones(4), "knows_source": np.zeros(4, dtype=np.uint8), "visited_by_any": np.zeros(5, dtype=np.uint8)},
        {"host": 0, "step": 0, "robots": np.array([0]), "positions": np.zeros((1, 2))},  # forged, first
        {"host": 0, "step": 0, "robots": np.arange(4), "positions": np.full((4, 2), 31.0)},
        {"host": 0, "final": {str(r): counters for r in range(4)}, "messages_rejected": 0, "time_by_layer_s": {},
         "process": "host-0", "peak_rss_kib": 1000, "compile_s": 0.5, "records_rejected": {}},
    ]
    for record in records:
        host.publish(telemetry_key("run", 0), encode_record(record))
    result = asyncio.run(asyncio.wait_for(recorder.record(None, time.perf_counter()), 30))
    assert result.summary["complete"] is False and result.summary["unreported_step_s"] == 0.1
    assert result.summary["records_rejected"]["telemetry"] == 1
    np.testing.assert_array_equal(result.trajectories[-1], [[0.0, 0.0], [31.0, 31.0], [31.0, 31.0], [31.0, 31.0]])


def test_the_wall_time_per_step_is_given_at_both_ends_of_a_run():
    from sim.run.summary import step_wall_figures

    ends = np.cumsum([0.0] + [0.010] * 5 + [0.020] * 10 + [0.030] * 5)
    figures = step_wall_figures(ends.tolist(), 5)
    assert figures["step_wall_first_ms"] == pytest.approx(10.0) and figures["step_wall_last_ms"] == pytest.approx(30.0)
    assert figures["step_wall_p50_ms"] == pytest.approx(20.0)
    short = step_wall_figures(ends[:9].tolist(), 5)
    assert short["step_wall_first_ms"] is None and short["step_wall_last_ms"] is None and short["step_wall_p50_ms"] is not None


def test_a_mixed_swarm_in_lockstep_does_not_depend_on_how_robots_are_spread_over_hosts(tiny_scenario):
    """Each host waits for exactly the messages that robots of other periods send: the run
    neither hangs nor changes when its robots are spread over three hosts. Robots with the
    longer period send fewer Information messages."""
    mixed = tiny_scenario(**{"robots.information_periods_s": "0.5,2", "robots.clock_offsets_s": "0,0.05"})
    one, three = run_scenario(mixed), run_scenario(mixed, hosts=3)
    assert one.summary["complete"] and comparable(one.summary) == comparable(three.summary)
    np.testing.assert_array_equal(one.trajectories, three.trajectories)
    uniform = run_scenario(tiny_scenario(**{"information.period_s": 0.5}))
    sent = lambda result: result.summary["bytes_sent_per_robot_by_layer"]["information"]
    assert 0 < sent(one) < sent(uniform)


def test_a_run_whose_reports_would_not_fit_a_payload_is_refused_before_it_starts(tiny_scenario):
    """A host's step report must fit one payload (16 MiB). A 100 m world of 0.1 m cells has a
    million cells: 20 robots' beliefs (a byte a cell, and the visited bits) are 22.5 MB, so the
    run is refused before anything is built, naming run.replay_robots and how many would fit;
    4 MiB robots' worth of per-robot figures in one host names robots.count."""
    from sim.run.settings import check_reports, step_report_bytes
    from sim.scenario import ScenarioError
    from transport.codec import MAX_PAYLOAD_BYTES

    fine = tiny_scenario(**{"world.size_m": 100.0, "world.cell_m": 0.1, "robots.count": 20, "run.replay_robots": 20})
    with pytest.raises(ScenarioError, match=r"run\.replay_robots.*at most 14 robots' beliefs per host"):
        run_scenario(fine)
    check_reports(fine, [list(range(0, 20, 2)), list(range(1, 20, 2))])  # 10 robots' beliefs a host fit
    crowded = tiny_scenario(**{"robots.count": 100_000, "world.size_m": 5000.0, "run.replay_robots": 0})
    assert step_report_bytes(crowded, 100_000, 0) > MAX_PAYLOAD_BYTES
    with pytest.raises(ScenarioError, match=r"robots\.count.*more processes"):
        check_reports(crowded, [list(range(100_000))])
    check_reports(crowded, [list(range(h, 100_000, 4)) for h in range(4)])


def test_a_step_report_is_no_larger_than_its_bound(tiny_scenario):
    """The bound the refusal uses holds for what a host really sends: its first step report
    (positions, plans, goals, metric figures and the kept robots' beliefs) of 4 robots in a
    60 m world, 2 of them kept for the replay."""
    import asyncio

    from sim.run.host import RobotHost
    from sim.run.settings import step_report_bytes
    from transport.keys import telemetry_key
    from transport.memory import MemoryHub, MemoryTransport

    scenario = tiny_scenario(**{"run.replay_robots": 2})
    hub = MemoryHub()
    payloads = []
    MemoryTransport(hub).subscribe(telemetry_key("run", "*"), lambda key, payload: payloads.append(payload))

    async def first_report():
        host = RobotHost(scenario, range(4), MemoryTransport(hub), "run")
        try:
            host._publish_step(-1)
        finally:
            host.close()

    asyncio.run(first_report())
    (payload,) = payloads
    assert 0.5 * step_report_bytes(scenario, 4, 2) < len(payload) <= step_report_bytes(scenario, 4, 2)


def test_a_host_that_fails_stops_its_robots_and_raises_the_error(tiny_scenario):
    """What a host cannot make up (its link to the run closed) ends its robots and the run with
    that error, instead of leaving them waiting for messages that are lost."""
    import asyncio

    from sim.run.host import RobotHost
    from transport.memory import MemoryHub, MemoryTransport

    scenario = tiny_scenario(**{"run.duration_s": 1000.0})
    hub = MemoryHub()
    lost = RuntimeError("link lost")

    async def run_until_failed():
        host = RobotHost(scenario, range(4), MemoryTransport(hub), "run")
        try:
            asyncio.get_running_loop().call_later(0.5, host.fail, lost)
            await asyncio.wait_for(host.run(), timeout=30.0)
        finally:
            host.close()

    with pytest.raises(RuntimeError) as error:
        asyncio.run(run_until_failed())
    assert error.value is lost


def test_a_real_time_run_reports_how_late_its_robots_were_and_a_lockstep_one_nothing(tiny_scenario, tmp_path, capsys):
    """A host whose batches take 30 ms longer each (faults.stall_ms: a slower CPU) cannot keep
    a round of 20 ms at speed 1: most rounds start late, the summary says by how much, and the
    CLI warns, naming the cause; under the lockstep clock nothing is late."""
    from sim.cli import main

    out = tmp_path / "late"
    code = main(["run", "demo", "--transport", "memory", "--robots", "2", "--duration", "1", "--clock", "realtime",
                 "--speed", "1", "--fault", "stall.ms=30", "--out", str(out), "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["late_rounds_fraction"] > 0.5 and summary["longest_late_s"] > 0.1
    err = capsys.readouterr().err
    assert "fell behind their clock" in err and "(CPU)" in err
    lockstep = run_scenario(tiny_scenario(**{"run.duration_s": 0.5}))
    assert lockstep.summary["late_rounds_fraction"] is None and lockstep.summary["longest_late_s"] is None


def test_a_stall_is_refused_under_the_lockstep_clock(tiny_scenario):
    with pytest.raises(ScenarioError, match="faults.stall_ms"):
        run_scenario(tiny_scenario(**{"faults.stall_ms": 5.0}))
