"""The monitor benchmark runs and its quality figures hold (timing is not asserted)."""

import sys
import time

import numpy as np

from services.bench import bench_monitor
from services.bench.common import HostStallMeter


def test_bench_monitor_quick():
    result = bench_monitor.run(quick=True)
    quality = result["quality"]
    assert quality["false_negatives_vs_hull"] == 0
    assert quality["false_positives_vs_hull"] == 0
    assert quality["mesh_collisions_missed"] == 0
    first = quality["first_index"]
    assert first["ours"] == first["hull_reference"] >= 0
    assert quality["colliding_waypoints"] > 0
    assert quality["max_clearance_error_m"] <= 1e-3
    assert result["median_ms"] > 0.0 and result["speedup_vs_best_peer"] > 0.0
    assert set(result["peers"]) == {"naive_fcl_mesh", "naive_fcl_mesh_first_hit", "brute_fcl_hull"}
    assert {"platform", "cpu_count"} <= set(result["machine"])


def test_the_host_stall_meter_records_a_hold_up_of_this_process_in_its_window():
    with HostStallMeter(threshold_s=0.1) as meter:
        time.sleep(0.05)
        before_ns = time.time_ns()
        interval = sys.getswitchinterval()
        sys.setswitchinterval(5.0)
        try:
            end = time.perf_counter() + 0.3
            while time.perf_counter() < end:  # holds the GIL: the meter's thread cannot run
                pass
        finally:
            sys.setswitchinterval(interval)
        time.sleep(0.05)
        after_ns = time.time_ns()
    assert any(250.0 <= ms <= 2000.0 for ms in meter.stalls_ms(before_ns, after_ns))
    assert meter.stalls_ms(after_ns + 10**9, after_ns + 2 * 10**9) == []  # outside the window


def test_with_against_without_tells_a_shift_from_the_noise():
    rng = np.random.default_rng(7)
    without = {"stop_ms": list(40 + 8 * rng.standard_normal(25)), "avoid_start_ms": list(90 + 15 * rng.standard_normal(25))}
    same = {"stop_ms": list(40 + 8 * rng.standard_normal(25)), "avoid_start_ms": list(90 + 15 * rng.standard_normal(25)) + [None]}
    later = {"stop_ms": [v + 16 for v in same["stop_ms"]], "avoid_start_ms": same["avoid_start_ms"]}
    alike = bench_monitor.with_against_without(same, without)
    assert alike["within_noise"] and alike["stop_ms"]["p"] >= bench_monitor.NOISE_P
    shifted = bench_monitor.with_against_without(later, without)
    assert not shifted["within_noise"] and shifted["stop_ms"]["p"] < bench_monitor.NOISE_P
    assert abs(shifted["stop_ms"]["difference_ms"] - alike["stop_ms"]["difference_ms"] - 16) < 1e-9
    assert shifted["avoid_start_ms"] == alike["avoid_start_ms"]  # a plan from rest's None is left out
