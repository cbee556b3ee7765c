"""The safety state machine: every transition and every failsafe (pure, simulated time)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.core.faults import FaultKind, ServoFault
from companion.core.hold import LocalPosition
from companion.service.state_machine import (
    SEVERITY_CRITICAL,
    FailsafeCause,
    Machine,
    ModeReport,
    Observation,
    Reply,
    Request,
    RequestMode,
    ResetEstimator,
    SafetyConfig,
    SetpointKind,
    State,
    Transition,
    hold_unavailable,
    on_mode_report,
    setpoint_kind,
    step,
)

CFG = SafetyConfig(targets_lost_timeout_s=0.5, attitude_timeout_s=0.5, failsafe_hover_s=2.0,
                   failsafe_retry_s=2.0, heartbeat_timeout_s=3.0)

GOOD = Observation(
    t_s=0.0, heartbeat_age_s=0.1, armed=True, in_control_mode=True, mode_name="OFFBOARD",
    landed=False, position_valid=True, attitude_age_s=0.01, targets_visible=True,
    depth_estimate_m=3.0, frame_age_s=0.05, height_m=3.0, tilt_deg=2.0,
)


def run(machine, obs, cfg=CFG, request=None):
    return step(machine, obs, cfg, request)


def ready_machine(obs=GOOD, cfg=CFG):
    m, _ = run(Machine(), replace(obs, armed=False, in_control_mode=False, mode_name="HOLD"), cfg)
    assert m.state == State.READY
    return m


def engaged_machine(t=0.0):
    m = ready_machine()
    m, actions = run(m, replace(GOOD, t_s=t), request=Request.ENGAGE)
    assert m.state == State.ENGAGED
    return m


def transitions(actions):
    return [(a.from_state, a.to_state) for a in actions if isinstance(a, Transition)]


def replies(actions):
    return [a for a in actions if isinstance(a, Reply)]


# ------------------------------------------------------------------------- start-up states


def test_idle_until_link_open_then_waiting():
    m, actions = run(Machine(), replace(GOOD, link_open=False))
    assert m.state == State.IDLE and not actions
    m, actions = run(m, replace(GOOD, heartbeat_age_s=None))
    assert m.state == State.WAITING_FOR_AUTOPILOT
    assert transitions(actions) == [(State.IDLE, State.WAITING_FOR_AUTOPILOT)]


def test_waiting_to_ready_on_heartbeat():
    m, _ = run(Machine(), replace(GOOD, heartbeat_age_s=None))
    m, actions = run(m, replace(GOOD, t_s=1.0, armed=False))
    assert m.state == State.READY
    assert (State.WAITING_FOR_AUTOPILOT, State.READY) in transitions(actions)


def test_heartbeat_lost_from_every_active_state():
    for m in (ready_machine(), engaged_machine()):
        m2, actions = run(m, replace(GOOD, t_s=5.0, heartbeat_age_s=3.5))
        assert m2.state == State.WAITING_FOR_AUTOPILOT
        assert "heartbeat lost" in actions[-1].reason


def test_link_closed_goes_idle():
    m, _ = run(engaged_machine(), replace(GOOD, link_open=False, t_s=1.0))
    assert m.state == State.IDLE


# ----------------------------------------------------------------------------------- engage


def test_engage_needs_each_precondition():
    cases = {
        "not armed": replace(GOOD, armed=False),
        "OFFBOARD": replace(GOOD, in_control_mode=False, mode_name="POSCTL"),
        "attitude": replace(GOOD, attitude_age_s=2.0),
        "targets": replace(GOOD, targets_visible=False),
        "GUID_OPTIONS": replace(GOOD, dialect="ardupilot", engage_blocker="GUID_OPTIONS bit 3 is not set"),
        "critical": replace(GOOD, system_critical=True),
        "camera frames are stale": replace(GOOD, frame_age_s=0.8),
        "none received": replace(GOOD, frame_age_s=None),
    }
    for words, obs in cases.items():
        m, actions = run(ready_machine(), obs, request=Request.ENGAGE)
        assert m.state == State.READY, words
        (reply,) = replies(actions)
        assert not reply.accepted and words in reply.message, (words, reply.message)


def test_explicit_engage_resets_estimator_and_replies():
    m, actions = run(ready_machine(), GOOD, request=Request.ENGAGE)
    assert m.state == State.ENGAGED
    assert any(isinstance(a, ResetEstimator) for a in actions)
    assert replies(actions)[0].accepted
    assert transitions(actions) == [(State.READY, State.ENGAGED)]


def test_ready_never_engages_without_request():
    m = ready_machine()
    for i in range(100):
        m, actions = run(m, replace(GOOD, t_s=i * 0.02))
        assert m.state == State.READY


def test_engage_on_mode_fires_once():
    cfg = replace(CFG, engage_on_mode=True)
    m = ready_machine(cfg=cfg)
    m, _ = run(m, replace(GOOD, t_s=1.0), cfg)
    assert m.state == State.ENGAGED
    # The pilot leaves the mode: disengage; coming back does not re-engage.
    m, _ = run(m, replace(GOOD, t_s=2.0, in_control_mode=False, mode_name="POSCTL"), cfg)
    assert m.state == State.READY
    m, _ = run(m, replace(GOOD, t_s=3.0), cfg)
    assert m.state == State.READY


def test_engage_on_mode_waits_for_targets_while_in_mode():
    cfg = replace(CFG, engage_on_mode=True)
    m = ready_machine(cfg=cfg)
    m, _ = run(m, replace(GOOD, t_s=1.0, targets_visible=False), cfg)
    assert m.state == State.READY
    m, _ = run(m, replace(GOOD, t_s=1.1), cfg)
    assert m.state == State.ENGAGED


def test_engage_on_mode_off_means_no_auto_engage():
    m = ready_machine()
    m, _ = run(m, replace(GOOD, t_s=1.0))
    assert m.state == State.READY


# -------------------------------------------------------------------------------- disengage


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(in_control_mode=False, mode_name="POSCTL"), "left the control mode"),
        (dict(armed=False), "disarmed"),
        (dict(system_critical=True), "critical"),
    ],
)
def test_leaving_mode_disengages_at_once(change, words):
    m, actions = run(engaged_machine(), replace(GOOD, t_s=0.02, **change))
    assert m.state == State.READY
    assert words in actions[-1].reason


def test_operator_disengage():
    m, actions = run(engaged_machine(), replace(GOOD, t_s=0.1), request=Request.DISENGAGE)
    assert m.state == State.READY
    assert replies(actions)[0].accepted


def test_disengage_when_ready_is_harmless():
    m, actions = run(ready_machine(), GOOD, request=Request.DISENGAGE)
    assert m.state == State.READY and replies(actions)[0].accepted


# -------------------------------------------------------------------------------- failsafes


def test_targets_lost_after_timeout_only():
    m = engaged_machine()
    m, _ = run(m, replace(GOOD, t_s=0.1, targets_visible=False))
    m, _ = run(m, replace(GOOD, t_s=0.55, targets_visible=False))
    assert m.state == State.ENGAGED  # 0.45 s < 0.5 s
    m, _ = run(m, replace(GOOD, t_s=0.7, targets_visible=True))  # back in view: timer resets
    m, _ = run(m, replace(GOOD, t_s=0.8, targets_visible=False))
    m, _ = run(m, replace(GOOD, t_s=1.2, targets_visible=False))
    assert m.state == State.ENGAGED
    m, actions = run(m, replace(GOOD, t_s=1.35, targets_visible=False))
    assert m.state == State.FAILSAFE and "targets lost" in actions[-1].reason
    assert m.failsafe is not None and m.failsafe.cause == FailsafeCause.TARGETS_LOST


Q_SINGULAR = ServoFault(FaultKind.Q_SINGULAR, "Q near singular")


@pytest.mark.parametrize(
    "change, words, cause",
    [
        (dict(attitude_age_s=0.8), "attitude stream stale", FailsafeCause.ATTITUDE_STALE),
        (dict(attitude_age_s=None), "attitude stream stale", FailsafeCause.ATTITUDE_STALE),
        (dict(fault=ServoFault(FaultKind.NON_FINITE_LAW, "non-finite numbers in the law")),
         "non-finite", FailsafeCause.SERVO_FAULT),
        (dict(fault=Q_SINGULAR), "singular", FailsafeCause.SERVO_FAULT),
        (dict(depth_estimate_m=45.0), "depth estimate", FailsafeCause.DEPTH_OUT_OF_RANGE),
        (dict(depth_estimate_m=0.1), "depth estimate", FailsafeCause.DEPTH_OUT_OF_RANGE),
        (dict(depth_estimate_m=float("nan")), "depth estimate", FailsafeCause.DEPTH_OUT_OF_RANGE),
        (dict(frame_age_s=0.8), "camera stream stale", FailsafeCause.CAMERA_STALE),
        (dict(frame_age_s=None), "camera stream stale", FailsafeCause.CAMERA_STALE),
        (dict(height_m=3.0 + 20.5), "above the engagement point", FailsafeCause.TOO_HIGH),
        (dict(tilt_deg=41.0), "tilt", FailsafeCause.TOO_TILTED),
        (dict(tilt_deg=float("nan")), "tilt", FailsafeCause.TOO_TILTED),
    ],
)
def test_each_failsafe(change, words, cause):
    m, actions = run(engaged_machine(), replace(GOOD, t_s=0.1, **change))
    assert m.state == State.FAILSAFE
    assert words in actions[-1].reason
    assert m.failsafe is not None and m.failsafe.cause == cause


def test_paper_depths_do_not_trip_the_failsafe():
    m = engaged_machine()
    m, _ = run(m, replace(GOOD, t_s=0.1, depth_estimate_m=12.5))
    assert m.state == State.ENGAGED


# ------------------------------------------------------------------ input ages, envelope


def test_a_camera_that_stops_fails_safe_after_the_frame_timeout_only():
    """A dead camera leaves its last frame's targets 'visible': its age is what trips."""
    cfg = replace(CFG, frame_timeout_s=0.5)
    m, actions = fly_through(
        engaged_machine(), cfg, (0.4, dict(frame_age_s=0.45), State.ENGAGED),
        (0.5, dict(frame_age_s=0.5), State.ENGAGED),  # at the limit: still fine
        (0.52, dict(frame_age_s=0.52), State.FAILSAFE))
    (t,) = [a for a in actions if isinstance(a, Transition)]
    assert "camera stream stale (newest 0.52 s old)" in t.reason
    assert t.severity == SEVERITY_CRITICAL
    # then the configured action, as for lost targets
    m, actions = run(m, replace(GOOD, t_s=0.52 + CFG.failsafe_hover_s, frame_age_s=3.0), cfg)
    assert [a.mode for a in actions if isinstance(a, RequestMode)] == ["hold"]


def fly_through(m, cfg, *steps):
    """Step `m` through (t, observation changes, state expected after) triples; the actions
    of the last step."""
    actions = []
    for t, change, expected in steps:
        m, actions = run(m, replace(GOOD, t_s=t, **change), cfg)
        assert m.state == expected, (t, change, m.reason)
    return m, actions


def test_the_height_limit_counts_from_the_engagement_point():
    cfg = replace(CFG, max_height_above_engagement_m=2.0)
    m = engaged_machine()  # engaged at 3 m
    assert m.engagement_height_m == 3.0
    _, actions = fly_through(
        m, cfg, (0.1, dict(height_m=4.9), State.ENGAGED),
        (0.2, dict(height_m=0.5), State.ENGAGED),  # descending is what it should do
        (0.3, dict(height_m=5.1), State.FAILSAFE))
    assert "height 2.10 m above the engagement point, over the 2 m limit" in actions[-1].reason


def test_the_height_reference_is_the_first_height_known_while_engaged():
    cfg = replace(CFG, max_height_above_engagement_m=2.0)
    m = ready_machine()
    m, _ = run(m, replace(GOOD, height_m=None), request=Request.ENGAGE)
    assert m.state == State.ENGAGED and m.engagement_height_m is None
    m, _ = fly_through(m, cfg, (0.1, dict(height_m=None), State.ENGAGED),  # nothing to bound
                       (0.2, dict(height_m=6.0), State.ENGAGED))
    assert m.engagement_height_m == 6.0
    fly_through(m, cfg, (0.3, dict(height_m=8.5), State.FAILSAFE))


def test_each_engagement_measures_from_its_own_start():
    cfg = replace(CFG, max_height_above_engagement_m=2.0)
    m = engaged_machine()
    m, _ = run(m, replace(GOOD, t_s=0.1), cfg, request=Request.DISENGAGE)
    assert m.state == State.READY
    m, _ = run(m, replace(GOOD, t_s=0.2, height_m=10.0), cfg, request=Request.ENGAGE)
    assert m.state == State.ENGAGED and m.engagement_height_m == 10.0
    fly_through(m, cfg, (0.3, dict(height_m=11.5), State.ENGAGED))


def test_the_default_envelope_stops_a_flight_away_not_the_approach():
    # The defaults (docs/SAFETY.md 12): the shaped approach flies down from its start at up
    # to approach.max_speed_vertical_m_s (1.5 m/s) and never above it.
    cfg = SafetyConfig()
    assert cfg.max_height_above_engagement_m == 1.0
    assert cfg.max_climb_rate_m_s == cfg.max_descent_rate_m_s == 2.5
    fly_through(engaged_machine(), cfg,
                (0.1, dict(height_m=3.05, climb_rate_m_s=0.3), State.ENGAGED),
                (0.2, dict(height_m=2.0, climb_rate_m_s=-1.5), State.ENGAGED),
                (0.3, dict(height_m=3.9, climb_rate_m_s=1.5), State.ENGAGED))
    _, actions = fly_through(engaged_machine(), cfg,
                             (0.1, dict(height_m=4.01, climb_rate_m_s=0.0), State.FAILSAFE))
    assert "height 1.01 m above the engagement point, over the 1 m limit" in actions[-1].reason


def test_the_vertical_speed_limits_are_on_the_measured_climb_rate():
    cfg = replace(CFG, max_climb_rate_m_s=2.5, max_descent_rate_m_s=2.0)
    m, actions = fly_through(engaged_machine(), cfg,
                             (0.1, dict(climb_rate_m_s=2.5), State.ENGAGED),  # at the limit
                             (0.2, dict(climb_rate_m_s=2.6), State.FAILSAFE))
    assert m.failsafe.cause == FailsafeCause.CLIMBING_TOO_FAST
    assert "climbing at 2.60 m/s, over the 2.5 m/s limit" in actions[-1].reason
    assert actions[-1].severity == SEVERITY_CRITICAL
    m, actions = fly_through(engaged_machine(), cfg,
                             (0.1, dict(climb_rate_m_s=-2.0), State.ENGAGED),
                             (0.2, dict(climb_rate_m_s=-2.1), State.FAILSAFE))
    assert m.failsafe.cause == FailsafeCause.DESCENDING_TOO_FAST
    assert "descending at 2.10 m/s, over the 2 m/s limit" in actions[-1].reason
    # without a fresh position there is no climb rate to bound (documented, not refused)
    fly_through(engaged_machine(), cfg, (0.1, dict(climb_rate_m_s=None), State.ENGAGED))
    # then the configured action, as for every failsafe
    m, actions = run(m, replace(GOOD, t_s=0.2 + CFG.failsafe_hover_s, climb_rate_m_s=0.0), cfg)
    assert [a.mode for a in actions if isinstance(a, RequestMode)] == ["hold"]


def test_the_tilt_limit_is_on_the_measured_tilt():
    cfg = replace(CFG, max_tilt_deg=30.0)
    _, actions = fly_through(engaged_machine(), cfg,
                             (0.1, dict(tilt_deg=30.0), State.ENGAGED),
                             (0.2, dict(tilt_deg=31.5), State.FAILSAFE))
    assert "tilt 31.5 deg over the 30 deg limit" in actions[-1].reason


def test_the_envelope_is_not_checked_outside_engagement():
    m = ready_machine()
    m, actions = run(m, replace(GOOD, t_s=0.1, armed=False, height_m=50.0, tilt_deg=60.0,
                                climb_rate_m_s=9.0, frame_age_s=None))
    assert m.state == State.READY and not transitions(actions)


def _into_failsafe(obs=GOOD):
    m, _ = run(engaged_machine(), replace(obs, t_s=0.1, fault=Q_SINGULAR))
    assert m.state == State.FAILSAFE
    return m


def test_failsafe_hovers_then_asks_hold_with_position():
    m = _into_failsafe()
    m, actions = run(m, replace(GOOD, t_s=1.0))
    assert not [a for a in actions if isinstance(a, RequestMode)]
    m, actions = run(m, replace(GOOD, t_s=2.2))
    (req,) = [a for a in actions if isinstance(a, RequestMode)]
    assert req.mode == "hold"
    # No repeat until the retry time, then again while the autopilot has not switched.
    m, actions = run(m, replace(GOOD, t_s=3.0))
    assert not [a for a in actions if isinstance(a, RequestMode)]
    m, actions = run(m, replace(GOOD, t_s=4.3))
    assert [a for a in actions if isinstance(a, RequestMode)]
    # The autopilot switches to hold: failsafe over, ready, never re-engaged.
    m, actions = run(m, replace(GOOD, t_s=4.5, in_control_mode=False, mode_name="HOLD"))
    assert m.state == State.READY


def test_the_failsafe_hold_is_one_that_reads_no_throttle_stick():
    """docs/SAFETY.md 13: ArduPilot's hold is BRAKE (LOITER reads the throttle stick as a
    climb rate: at minimum it descends into the ground), PX4's is AUTO.LOITER."""
    for dialect, mode in (("px4", "hold"), ("ardupilot", "brake")):
        obs = replace(GOOD, dialect=dialect)
        m, _ = run(engaged_machine(), replace(obs, t_s=0.1, fault=Q_SINGULAR))
        m, actions = run(m, replace(obs, t_s=2.2))
        (req,) = [a for a in actions if isinstance(a, RequestMode)]
        assert req.mode == mode and mode.upper() in req.reason
        m, _ = run(engaged_machine(), replace(obs, t_s=0.1, fault=Q_SINGULAR))
        m, actions = run(m, replace(obs, t_s=2.2, position_valid=False))
        (req,) = [a for a in actions if isinstance(a, RequestMode)]
        assert req.mode == "land"


def test_failsafe_lands_without_position():
    m = _into_failsafe()
    m, actions = run(m, replace(GOOD, t_s=2.2, position_valid=False))
    (req,) = [a for a in actions if isinstance(a, RequestMode)]
    assert req.mode == "land" and "no valid position" in req.reason


def test_failsafe_land_configured():
    cfg = replace(CFG, failsafe_action="land")
    m, _ = run(engaged_machine(), replace(GOOD, t_s=0.1, fault=ServoFault(FaultKind.NON_FINITE_SETPOINT, "x")), cfg)
    m, actions = run(m, replace(GOOD, t_s=2.2), cfg)
    assert [a for a in actions if isinstance(a, RequestMode)][0].mode == "land"


def test_failsafe_refuses_engage_and_allows_disengage():
    m = _into_failsafe()
    m, actions = run(m, replace(GOOD, t_s=0.5), request=Request.ENGAGE)
    assert m.state == State.FAILSAFE and not replies(actions)[0].accepted
    m, actions = run(m, replace(GOOD, t_s=0.6), request=Request.DISENGAGE)
    assert m.state == State.READY


def test_pilot_taking_over_during_failsafe():
    m = _into_failsafe()
    m, _ = run(m, replace(GOOD, t_s=0.5, in_control_mode=False, mode_name="POSCTL"))
    assert m.state == State.READY


# ------------------------------------------------- a HEARTBEAT's mode report, at its receipt


def _machine_in(state: State) -> Machine:
    return {State.READY: ready_machine, State.ENGAGED: engaged_machine,
            State.FAILSAFE: _into_failsafe}[state]()


@given(state=st.sampled_from([State.READY, State.ENGAGED, State.FAILSAFE]),
       armed=st.booleans(), in_mode=st.booleans(), critical=st.booleans())
def test_a_mode_report_hands_back_at_once_as_the_next_step_would(state, armed, in_mode,
                                                                 critical):
    """The report's transition is the one the next step would make on the same HEARTBEAT,
    made at its receipt; that step then has nothing left to do about it."""
    m = _machine_in(state)
    mode = "OFFBOARD" if in_mode else "POSCTL"
    report = ModeReport(t_s=0.3, armed=armed, in_control_mode=in_mode, mode_name=mode,
                        system_critical=critical)
    obs = replace(GOOD, t_s=0.3, armed=armed, in_control_mode=in_mode, mode_name=mode,
                  system_critical=critical)
    now, now_actions = on_mode_report(m, report)
    later, later_actions = run(m, obs)
    out_of_control = not armed or not in_mode or critical
    if state != State.READY and out_of_control:
        assert now.state == later.state == State.READY
        assert now_actions == [a for a in later_actions if isinstance(a, Transition)]
        _, after = run(now, obs)
        assert not transitions(after)
    else:
        assert now == m and not now_actions


def test_a_mode_report_never_engages():
    m = ready_machine()
    report = ModeReport(t_s=0.1, armed=True, in_control_mode=True, mode_name="OFFBOARD",
                        system_critical=False)
    assert on_mode_report(m, report) == (m, [])


# ------------------------------------------------------------------------ setpoint semantics


def test_setpoint_kinds_px4():
    m = ready_machine()
    not_in_mode = replace(GOOD, in_control_mode=False)
    assert setpoint_kind(m, not_in_mode) == SetpointKind.NEUTRAL  # PX4 streams from ready
    assert setpoint_kind(engaged_machine(), GOOD) == SetpointKind.CONTROL
    assert setpoint_kind(_into_failsafe(), GOOD) == SetpointKind.FAILSAFE_LEVEL
    assert setpoint_kind(Machine(), GOOD) == SetpointKind.NONE


def test_setpoint_kinds_ardupilot_only_in_guided_nogps():
    ap = replace(GOOD, dialect="ardupilot", mode_name="GUIDED", in_control_mode=False)
    m = ready_machine(ap)
    assert setpoint_kind(m, ap) == SetpointKind.NONE
    in_mode = replace(ap, in_control_mode=True, mode_name="GUIDED_NOGPS")
    assert setpoint_kind(m, replace(in_mode, landed=True)) == SetpointKind.NEUTRAL
    assert setpoint_kind(m, replace(in_mode, local_position=HERE)) == SetpointKind.HOLD
    assert setpoint_kind(m, replace(ap, local_position=HERE)) == SetpointKind.NONE


HERE = LocalPosition(0.0, np.array([1.0, 2.0, -3.0]), np.zeros(3))


def test_ready_in_the_air_holds_in_closed_loop_and_says_when_it_cannot():
    """docs/SAFETY.md 13: ready in the air the companion holds on the local position; in the
    control mode without one it sends nothing (the autopilot's own hold or setpoint-loss
    action) and says why; on the ground it stays level at zero thrust."""
    for dialect, then in (("px4", "COM_OBL_RC_ACT"), ("ardupilot", "GUID_TIMEOUT")):
        obs = replace(GOOD, dialect=dialect, local_position=HERE)
        m = ready_machine(obs)
        assert setpoint_kind(m, obs) == SetpointKind.HOLD
        assert hold_unavailable(m, obs) is None
        blind = replace(obs, local_position=None, position_valid=False)
        assert setpoint_kind(m, blind) == SetpointKind.NONE
        assert then in hold_unavailable(m, blind)
        assert setpoint_kind(m, replace(blind, landed=True)) == SetpointKind.NEUTRAL
        assert hold_unavailable(m, replace(blind, landed=True)) is None
        # engaged, the servo flies: no hold
        assert hold_unavailable(engaged_machine(), blind) is None
    # PX4 outside OFFBOARD without a position: the level stream that lets the switch happen
    px4_blind = replace(GOOD, in_control_mode=False, mode_name="POSCTL")
    assert setpoint_kind(ready_machine(), px4_blind) == SetpointKind.NEUTRAL


def test_transition_text_for_statustext():
    m, actions = run(ready_machine(), GOOD, request=Request.ENGAGE)
    t = [a for a in actions if isinstance(a, Transition)][0]
    assert t.text().startswith("IBVS engaged")
    assert len(t.text()) <= 200



def test_disengage_without_a_heartbeat_is_already_satisfied():
    """Nothing can be engaged without an autopilot, so a disengage is answered OK, not refused."""
    m = engaged_machine()
    m2, actions = run(m, replace(GOOD, t_s=5.0, heartbeat_age_s=3.5), request=Request.DISENGAGE)
    assert m2.state == State.WAITING_FOR_AUTOPILOT
    assert [r.accepted for r in replies(actions)] == [True]
    _, actions = run(m2, replace(GOOD, t_s=6.0, heartbeat_age_s=4.5), request=Request.ENGAGE)
    assert [r.accepted for r in replies(actions)] == [False]
