"""The pilot's throttle stick as ArduCopter's LOITER, ALT_HOLD and POSHOLD read it (pure):
a climb-rate demand (ArduCopter `Copter::get_pilot_desired_climb_rate_ms`, Attitude.cpp),
reached at the pilot's vertical acceleration (`PILOT_ACCEL_Z`). PX4's HOLD ignores the sticks.

ArduCopter SITL without a transmitter holds the throttle channel at 1000 (stick down), and
those modes then descend at the pilot's full rate (identified 2.36 m/s within 1.5 s,
docs/STANDIN.md); RC_CHANNELS_OVERRIDE moves the stick.
"""

from __future__ import annotations

# The ArduPilot modes that turn the throttle stick into a climb rate
THROTTLE_STICK_MODES = frozenset({"loiter", "alt_hold", "poshold"})
RC_MIN_PWM, RC_MAX_PWM = 1000.0, 2000.0  # RC3_MIN / RC3_MAX of the autotest's copter.parm
RC_OVERRIDE_IGNORE = (0, 65535)  # RC_CHANNELS_OVERRIDE: release / leave the channel as it is


def pilot_climb_rate_m_s(throttle_pwm: float, speed_up_cm_s: float, speed_dn_cm_s: float,
                         deadzone: float) -> float:
    """The climb rate (m/s, up) the stick asks for: none inside THR_DZ of mid-stick, then
    linear to PILOT_SPEED_UP at full stick and PILOT_SPEED_DN (PILOT_SPEED_UP when 0) at
    minimum stick."""
    span = RC_MAX_PWM - RC_MIN_PWM
    control = min(max((throttle_pwm - RC_MIN_PWM) / span * 1000.0, 0.0), 1000.0)
    deadzone = min(max(deadzone, 0.0), 400.0)
    mid = 500.0
    top, bottom = mid + deadzone, mid - deadzone
    down = speed_dn_cm_s if speed_dn_cm_s > 0 else speed_up_cm_s
    if control < bottom:
        return down * 0.01 * (control - bottom) / bottom
    if control > top:
        return speed_up_cm_s * 0.01 * (control - top) / (1000.0 - top)
    return 0.0


def ramp_toward(current: float, target: float, max_step: float) -> float:
    """`current` moved toward `target` by at most `max_step` (the acceleration limit)."""
    return current + min(max(target - current, -max_step), max_step)
