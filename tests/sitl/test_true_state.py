"""The simulator's true state in the pattern frame (sim/sitl/true_state.py): geodetic to local,
the origin at the spawn point, and the smoothing of the 1e-7 degree position steps."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.sitl.true_state import (
    DEG_E7,
    Geodetic,
    TruePoseTracker,
    TrueSample,
    from_hil_state_quaternion,
    from_sim_state,
    local_ned,
)

ORIGIN = Geodetic(-35.0, 149.165237, 584.0)  # near ArduPilot SITL's default home
# WGS-84 lengths of a degree at 35 degrees latitude (published tables): 110 941 m of latitude,
# 91 288 m of longitude; the tangent plane agrees to far better than the 0.05 % allowed
M_PER_DEG_LAT_35, M_PER_DEG_LON_35 = 110_941.0, 91_288.0


def test_local_ned_matches_the_length_of_a_degree_and_the_height():
    north = local_ned(ORIGIN, Geodetic(ORIGIN.lat_deg + 1e-4, ORIGIN.lon_deg, ORIGIN.alt_m))
    east = local_ned(ORIGIN, Geodetic(ORIGIN.lat_deg, ORIGIN.lon_deg + 1e-4, ORIGIN.alt_m))
    up = local_ned(ORIGIN, Geodetic(ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m + 3.0))
    assert math.isclose(north[0], 1e-4 * M_PER_DEG_LAT_35, rel_tol=5e-4)
    assert abs(north[1]) < 1e-9 and abs(east[0]) < 1e-9
    assert math.isclose(east[1], 1e-4 * M_PER_DEG_LON_35, rel_tol=5e-4)
    assert up.tolist() == [0.0, 0.0, -3.0]  # NED: up is negative z


def _sample(t: float, north_m: float, east_m: float, down_m: float, v) -> TrueSample:
    """A report as the SITLs give it: latitude and longitude rounded to 1e-7 degree."""
    lat = ORIGIN.lat_deg + north_m / M_PER_DEG_LAT_35
    lon = ORIGIN.lon_deg + east_m / M_PER_DEG_LON_35
    where = Geodetic(round(lat / DEG_E7) * DEG_E7, round(lon / DEG_E7) * DEG_E7,
                     ORIGIN.alt_m - down_m)
    return TrueSample(t, where, np.array([1.0, 0, 0, 0]), np.asarray(v, float), np.zeros(3))


def test_the_first_sample_is_the_spawn_point_on_the_floor():
    tracker = TruePoseTracker((2.0, 1.5))
    first = tracker.update(_sample(3.0, 0.0, 0.0, 0.0, (0, 0, 0)))
    assert first.position_ned.tolist() == [2.0, 1.5, 0.0]
    later = tracker.update(_sample(3.02, 0.0, 0.0, -1.0, (0, 0, 0)))
    assert later.position_ned[2] < -0.06  # rising, pulled toward the reported 1 m
    assert tracker.update(_sample(3.01, 0.0, 0.0, 0.0, (0, 0, 0))) is None  # older: refused


@settings(max_examples=40, deadline=None)
@given(vn=st.floats(-1.5, 1.5), ve=st.floats(-1.5, 1.5), vd=st.floats(-0.8, 0.8),
       n0=st.floats(-0.5, 0.5), e0=st.floats(-0.5, 0.5))
def test_the_tracker_stays_within_a_reporting_step_of_the_truth_and_moves_smoothly(
        vn, ve, vd, n0, e0):
    tracker = TruePoseTracker((0.0, 0.0), blend_s=0.3)
    tracker.update(_sample(0.0, 0.0, 0.0, 0.0, (0, 0, 0)))  # the origin, exactly
    v = np.array([vn, ve, vd])
    start = np.array([n0, e0, -2.0])
    tracker.update(_sample(0.02, *start, v))
    tracker.update(_sample(2.0, *start, v))  # after a gap: taken as reported
    previous = None
    for k in range(1, 151):  # 3 s at 50 Hz, as the SITLs stream it
        t = 2.0 + 0.02 * k
        truth = start + v * (t - 2.0)
        state = tracker.update(_sample(t, *truth, v))
        if k > 1:
            # 1e-7 degree of latitude is 1.11 cm: the reports are off by half of that at most
            assert np.linalg.norm(state.position_ned - truth) < 0.012
            # and the steps between samples follow the velocity, not the 1.1 cm quantum
            step = state.position_ned - previous
            assert np.linalg.norm(step - v * 0.02) < 0.002
        previous = state.position_ned


def test_messages_decode_with_their_units():
    hil = SimpleNamespace(time_usec=19_380_000, lat=473977432, lon=85455942, alt=489399,
                          attitude_quaternion=[-1.0, 0.0, 0.0, 0.0], vx=12, vy=-3, vz=50,
                          rollspeed=0.1, pitchspeed=0.2, yawspeed=0.3)
    s = from_hil_state_quaternion(hil)
    assert s.t_s == 19.38 and s.where.alt_m == 489.399
    assert s.quat_wxyz.tolist() == [1.0, 0.0, 0.0, 0.0]  # the same attitude, w >= 0
    assert np.allclose(s.velocity_ned, [0.12, -0.03, 0.5])
    sim = SimpleNamespace(lat_int=-353632621, lon_int=1491652374, alt=584.09, q1=1.0, q2=0.0,
                          q3=0.0, q4=0.0, vn=0.5, ve=0.0, vd=-0.1, xgyro=0.0, ygyro=0.0,
                          zgyro=0.0)
    s = from_sim_state(sim, 11.362)
    assert s.t_s == 11.362 and math.isclose(s.where.lat_deg, -35.3632621)
    assert s.velocity_ned.tolist() == [0.5, 0.0, -0.1]
