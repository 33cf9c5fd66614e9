"""Control records from the network are checked before they are used: what a host, the
launcher or a viewer reads is what its key carries, or it is dropped."""

from __future__ import annotations

import numpy as np
import pytest

from sim.run.records import RecordError, clock_record, final_record, spec_record, step_record

STEP = {"host": 1, "step": 4, "robots": np.array([2, 3]), "positions": np.zeros((2, 2)),
        "plans": np.zeros((2, 5, 2)), "goals": np.ones((2, 2)),
        "visited_cells": np.array([9, 0]), "squared_error": np.array([0.5, 0.0]), "knows_source": np.array([1, 0], dtype=np.uint8),
        "visited_by_any": np.packbits(np.ones(9, dtype=bool)),
        "belief_robots": np.array([3]), "psi_levels": np.zeros((1, 9), dtype=np.uint8), "visited_bits": np.zeros((1, 2), dtype=np.uint8)}
COUNTERS = {"messages_sent": 3, "bytes_sent": 300, "deliveries": 2, "deliveries_dropped": 0, "messages_withheld": 1,
            "non_finite_messages": 0, "bytes_sent_by_layer": {"planning": 300}, "clock_rounds": 50, "late_rounds": 2, "waited_rounds": 1,
            "longest_late_s": 0.05, "longest_lead_s": 0.2}
FINAL = {"host": 1, "final": {"2": COUNTERS, "3": COUNTERS}, "messages_rejected": 0,
         "time_by_layer_s": {"planning": 0.5}, "process": "host-1", "peak_rss_kib": 1000, "compile_s": 0.5, "records_rejected": {"clock": 1}}


def test_what_hosts_and_the_launcher_send_passes():
    assert step_record(dict(STEP), 4, 9) == STEP
    assert final_record(dict(FINAL), 4) == FINAL
    assert clock_record({"stop_after": -1}) and clock_record({"done": True})
    assert spec_record({"run": "demo-1a2b", "source": "demo.toml", "scenario": {}, "realtime_speed": 0.0})


@pytest.mark.parametrize("change, words", [
    ({"robots": None}, "robots must be an array"),
    ({"robots": np.array([2, 4])}, "ids from 0 to 3"),
    ({"robots": np.array([2, 2])}, "distinct"),
    ({"robots": np.array([2.0, 3.0])}, "whole numbers"),
    ({"positions": np.zeros((3, 2))}, "positions has shape"),
    ({"positions": np.array([[0.0, np.nan], [0.0, 0.0]])}, "non-finite"),
    ({"visited_cells": np.array([9])}, "visited_cells has shape"),
    ({"visited_cells": np.array([10, 0])}, "counts from 0 to 9"),
    ({"squared_error": np.array([np.nan, 0.0])}, "non-finite"),
    ({"visited_by_any": np.zeros(1, dtype=np.uint8)}, "visited_by_any has shape"),
    ({"knows_source": None}, "come together"),
    ({"belief_robots": np.array([1])}, "belief_robots must be distinct robots of the report"),
    ({"psi_levels": np.zeros((2, 9), dtype=np.uint8)}, "psi_levels has shape"),
    ({"psi_levels": np.full((1, 9), 300)}, "psi_levels must be bytes"),
    ({"visited_bits": None}, "come together"),
    ({"goals": None}, "plans and goals come together"),
    ({"step": -2}, "step must be a whole number of at least -1"),
    ({"host": True}, "host must be a whole number"),
])
def test_a_step_report_that_is_not_one_is_refused(change, words):
    record = {k: v for k, v in {**STEP, **change}.items() if v is not None}
    with pytest.raises(RecordError, match=words):
        step_record(record, 4, 9)


@pytest.mark.parametrize("change, words", [
    ({"final": {}}, "final must map"),
    ({"final": {"7": COUNTERS}}, "robot ids from 0 to 3"),
    ({"final": {"2": {**COUNTERS, "bytes_sent": -1}}}, "final.2.bytes_sent"),
    ({"final": {"2": {**COUNTERS, "longest_late_s": float("nan")}}}, "final.2.longest_late_s"),
    ({"final": {"2": {k: v for k, v in COUNTERS.items() if k != "bytes_sent_by_layer"}}}, "bytes_sent_by_layer"),
    ({"time_by_layer_s": {"planning": float("nan")}}, "time_by_layer_s.planning"),
    ({"process": 3}, "process"),
])
def test_a_final_report_that_is_not_one_is_refused(change, words):
    with pytest.raises(RecordError, match=words):
        final_record({**FINAL, **change}, 4)


@pytest.mark.parametrize("record", [{"stop_after": 3, "done": True}, {"stop_after": "soon"}, {"stop_after": -5},
                                    {"done": False}, {}])
def test_a_clock_record_of_another_form_is_refused(record):
    with pytest.raises(RecordError):
        clock_record(record)


@pytest.mark.parametrize("record", [{"run": "a/b", "source": "x", "scenario": {}, "realtime_speed": 0.0},
                                    {"run": "r", "source": "x", "scenario": [], "realtime_speed": 0.0},
                                    {"run": "r", "source": "x", "scenario": {}, "realtime_speed": -1.0},
                                    {"run": "r"}])
def test_an_announcement_of_another_form_is_refused(record):
    with pytest.raises(RecordError):
        spec_record(record)
