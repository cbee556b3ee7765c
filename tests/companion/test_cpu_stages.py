"""The stage a profiler's stack sample is charged to (companion.service.cpu_stages)."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from companion.service import cpu_stages as cs

RAW = """\
thread (101): MainThread;run (asyncio/runners.py:118);_run_once (asyncio/base_events.py:1922);select (selectors.py:468) 7
thread (101): MainThread;_run_once (asyncio/base_events.py:1922);_on_readable (companion/link/transport.py:228);decode (pymavlink/dialects/v20/common.py:100) 5
thread (101): MainThread;step (companion/service/setpoints.py:130);tick (companion/service/control_loop.py:460);compute_law (companion/core/law.py:150);norm (numpy/linalg/_linalg.py:2768) 11
thread (101): MainThread;record_frame (companion/service/frames.py:200);write (companion/service/flight_log.py:90);iterencode (json/encoder.py:258) 3
thread (202): camera sim://127.0.0.1:5610;_bootstrap (threading.py:1002);_run (companion/io/sim_source.py:109);put (companion/io/latest_slot.py:40);notify_all (threading.py:400) 4
thread (303): ibvs-vision_0;_worker (concurrent/futures/thread.py:81);detect (companion/service/frames.py:180);update (companion/vision/tracker.py:193) 9
thread (404): asyncio_0;_bootstrap (threading.py:1002);_worker (concurrent/futures/thread.py:81) 2
not a sample line
"""


def test_each_sample_goes_to_the_stage_of_its_innermost_known_frame():
    prof = cs.profile(cs.parse_raw(RAW.splitlines()))
    assert prof.samples == {"mavlink": 5, "vision": 9, "control": 11, "logging": 3,
                            "frame_transport": 4, "event_loop": 7, "other": 2}
    assert prof.total == 41
    assert prof.threads == {101: ("MainThread", 26), 202: ("camera sim://127.0.0.1:5610", 4),
                            303: ("ibvs-vision_0", 9), 404: ("asyncio_0", 2)}


def test_a_stack_without_a_known_frame_is_other_and_an_empty_profile_has_no_shares():
    assert cs.stage_of(("main (tool.py:1)", "f (numpy/core.py:2)")) == "other"
    assert cs.stage_of(()) == "other"
    assert set(cs.StageProfile().fractions().values()) == {0.0}


@given(st.lists(st.integers(0, 10_000), min_size=len(cs.STAGES), max_size=len(cs.STAGES)),
       st.floats(0.0, 10_000.0))
def test_the_split_shares_out_the_whole_cpu_time(counts, cpu_ms):
    prof = cs.StageProfile(samples=dict(zip(cs.STAGES, counts, strict=True)))
    split = cs.split_cpu_ms(cpu_ms, prof)
    # each share is rounded to 0.01 ms: the sum is off by at most half of that per stage
    expected = cpu_ms if sum(counts) else 0.0
    assert abs(sum(split.values()) - expected) <= 0.005 * len(cs.STAGES) + 1e-9
    assert all(v >= 0.0 for v in split.values())


def test_the_flight_cpu_watch_interpolates_between_readings_and_keeps_ended_threads(tmp_path):
    from companion.service.flight_cpu_bench import CompanionWatch

    watch = CompanionWatch(tmp_path, None)
    # (monotonic s, process CPU s, {tid: CPU s}); thread 12 ended between the readings
    watch.readings = [(10.0, 1.0, {11: 0.8, 12: 0.2}), (10.5, 2.0, {11: 1.6})]
    cpu, threads = watch.cpu_at(10.25)
    assert abs(cpu - 1.5) < 1e-12
    assert abs(threads[11] - 1.2) < 1e-12 and abs(threads[12] - 0.2) < 1e-12
    assert watch.cpu_at(9.0) is None and watch.cpu_at(11.0) is None  # outside: not read


def test_each_thread_s_cpu_goes_to_the_stages_of_its_own_samples():
    prof = cs.profile(cs.parse_raw(RAW.splitlines()))
    # thread 101: 26 samples (7 event loop, 5 MAVLink, 11 control, 3 logging); 303: vision;
    # 999 never sampled; 10 ms of the process outside the threads read
    split = cs.split_threads_ms({101: 26.0, 303: 9.0, 999: 4.0}, 49.0, prof)
    assert split == {"mavlink": 5.0, "vision": 9.0, "control": 11.0, "logging": 3.0,
                     "frame_transport": 0.0, "event_loop": 7.0, "other": 14.0}
