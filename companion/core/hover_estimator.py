"""Online hover-thrust estimate from the accelerometer (an extension beyond the paper).

The paper's law has no integral action, so a wrong hover-thrust value is a constant force
error it cannot reject (docs/GAINS.md §6.1: 0.4 % decided a flight). Like PX4's
mc_hover_thrust_estimator, a one-state Kalman filter refines the hover thrust from the
measured specific force against the commanded thrust.

Measurement model. The rotors push along body -z, so the accelerometer's body-z specific
force (HIGHRES_IMU z, FRD, m/s^2) is, whatever the attitude or the motion,

    -f_z = g * c(u) / c(u_h)        c(u) = f u^2 + (1 - f) u     (docs/WIRE.md §2.8)

where u is the normalized thrust the motors actually produce (the command through the
motors' first-order lag) and u_h the true hover thrust. With the state theta = 1 / c(u_h)
the model is linear in theta (z = g c(u) theta), so the filter is an exact linear Kalman
filter; theta follows a random walk so a draining battery or a new payload is tracked.

Where the model holds. Near hover, and only there: with the command far from hover the
motors and the autopilot's mixer are where a linear thrust model is wrong (the top of the
throttle range, the mixer's attitude priority, ArduCopter SITL's thrust falling with the
climb speed), and a fast vertical speed adds rotor inflow and drag the model does not
have: learning from every sample, the estimate inflates from 0.37 to 0.42 that way in a
saturated climb on ArduCopter SITL. So a sample updates the estimate only while the thrust in effect is within
`max_offset_from_hover` of the estimate (relative thrust), the command was not clipped or
rate-limited, the measured vertical speed is under `max_vertical_speed_m_s`, and
`settle_s` has passed since the last sample that was not (the motors' lag, the mixer's
and the autopilot's throttle path recover).

Pure: state in, state out; time on the autopilot clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from companion.core.errors import CoreError
from companion.core.thrust_model import thrust_curve

GRAVITY = 9.80665


@dataclass(frozen=True)
class HoverEstimatorParams:
    accel_noise_m_s2: float = 1.0  # std of one accelerometer sample, vibration included
    process_noise_per_s: float = 1e-5  # variance growth of theta per second (random walk)
    initial_std: float = 0.1  # std of the initial hover value (normalized thrust)
    motor_time_constant_s: float = 0.03
    motor_curve_factor: float = 0.0
    min_thrust_for_update: float = 0.15  # below this the vehicle may be on the ground
    innovation_gate_sigma: float = 3.0  # innovations are clipped to this many sigmas
    hover_bounds: tuple[float, float] = (0.05, 0.95)
    # Where the measurement model holds (see the module's docstring).
    max_offset_from_hover: float = 0.25  # |c(u) / c(u_h) - 1|: within 0.25 g of hover
    max_vertical_speed_m_s: float = 0.3
    settle_s: float = 0.5

    def __post_init__(self) -> None:
        if not (self.accel_noise_m_s2 > 0 and self.process_noise_per_s >= 0 and self.initial_std > 0):
            raise CoreError("hover estimator noises must be positive")
        if not (self.max_offset_from_hover > 0 and self.max_vertical_speed_m_s > 0
                and self.settle_s >= 0):
            raise CoreError("hover estimator validity band must be positive")
        lo, hi = self.hover_bounds
        if not 0.0 < lo < hi < 1.0:
            raise CoreError(f"hover bounds must satisfy 0 < lo < hi < 1, got {self.hover_bounds}")


@dataclass(frozen=True)
class HoverThrustEstimate:
    theta: float  # 1 / c(u_h)
    variance: float  # of theta
    applied_thrust: float  # the lagged command: what the motors produce now
    t_s: float | None  # time of the last sample (autopilot clock)
    curve_factor: float = 0.0
    updates: int = 0
    last_innovation_m_s2: float = 0.0
    outside_model_s: float | None = None  # the last sample outside the model's validity

    @property
    def hover_thrust(self) -> float:
        c = 1.0 / self.theta
        f = self.curve_factor
        if f <= 1e-12:
            return c
        b = 1.0 - f
        return (-b + math.sqrt(b * b + 4.0 * f * c)) / (2.0 * f)

    @property
    def hover_std(self) -> float:
        """Approximate std of the hover thrust (first order in theta's std)."""
        c = 1.0 / self.theta
        dc_dtheta = c * c
        f = self.curve_factor
        du_dc = 1.0 / (2.0 * f * self.hover_thrust + 1.0 - f)
        return math.sqrt(self.variance) * dc_dtheta * du_dc


def initial_estimate(hover_thrust: float, params: HoverEstimatorParams) -> HoverThrustEstimate:
    """Start from the configured (or the autopilot's) hover thrust."""
    if not 0.0 < hover_thrust < 1.0:
        raise CoreError(f"hover thrust must be in (0, 1), got {hover_thrust}")
    f = params.motor_curve_factor
    c = thrust_curve(hover_thrust, f)
    theta = 1.0 / c
    # d theta / d u = -(2 f u + 1 - f) / c^2
    dtheta_du = (2.0 * f * hover_thrust + 1.0 - f) / (c * c)
    return HoverThrustEstimate(
        theta=theta,
        variance=(params.initial_std * dtheta_du) ** 2,
        applied_thrust=hover_thrust,
        t_s=None,
        curve_factor=f,
    )


def update(
    est: HoverThrustEstimate,
    params: HoverEstimatorParams,
    t_s: float,
    commanded_thrust: float,
    specific_force_z_m_s2: float,
    *,
    airborne: bool = True,
    command_limited: bool = False,
    vertical_speed_m_s: float | None = None,
) -> HoverThrustEstimate:
    """One accelerometer sample: propagate the motor lag and theta, then correct.

    `commanded_thrust` is the normalized thrust last sent (held since the previous sample),
    `command_limited` whether a limit clipped or rate-limited it; `specific_force_z_m_s2` is
    HIGHRES_IMU zacc (FRD, about -9.81 in hover); `vertical_speed_m_s` the measured one
    (None: unknown). Samples taken on the ground, at low thrust, outside the model's
    validity (and `settle_s` after it), or that are not finite only advance the time.
    """
    if est.t_s is None or not math.isfinite(t_s) or t_s <= est.t_s:
        # First sample, or time went backwards (a reboot, a replay): restart the clock only.
        return replace(est, t_s=t_s if math.isfinite(t_s) else est.t_s, applied_thrust=commanded_thrust)
    dt = min(t_s - est.t_s, 1.0)
    alpha = 1.0 - math.exp(-dt / params.motor_time_constant_s)
    applied = est.applied_thrust + alpha * (commanded_thrust - est.applied_thrust)
    variance = est.variance + params.process_noise_per_s * dt
    est = replace(est, t_s=t_s, applied_thrust=applied, variance=variance)
    usable = (
        airborne
        and math.isfinite(specific_force_z_m_s2)
        and math.isfinite(commanded_thrust)
        and applied >= params.min_thrust_for_update
    )
    if not usable:
        return est
    if not _model_holds(est, params, applied, commanded_thrust, command_limited,
                        vertical_speed_m_s):
        return replace(est, outside_model_s=t_s)
    if est.outside_model_s is not None and t_s - est.outside_model_s < params.settle_s:
        return est
    H = GRAVITY * thrust_curve(applied, params.motor_curve_factor)
    z = -specific_force_z_m_s2
    innovation = z - H * est.theta
    R = params.accel_noise_m_s2**2
    S = H * variance * H + R
    gate = params.innovation_gate_sigma * math.sqrt(S)
    clipped = min(max(innovation, -gate), gate)  # robust against spikes and bumps
    K = variance * H / S
    theta = est.theta + K * clipped
    variance = (1.0 - K * H) * variance
    lo, hi = params.hover_bounds
    f = params.motor_curve_factor
    theta = min(max(theta, 1.0 / thrust_curve(hi, f)), 1.0 / thrust_curve(lo, f))
    return replace(
        est, theta=theta, variance=variance, updates=est.updates + 1, last_innovation_m_s2=innovation
    )


def _model_holds(est: HoverThrustEstimate, params: HoverEstimatorParams, applied: float,
                 commanded: float, command_limited: bool, vertical_speed_m_s: float | None
                 ) -> bool:
    """Whether the thrust model is right for this sample: near hover, both the thrust in
    effect and the command, unclipped, at a low vertical speed."""
    if command_limited:
        return False
    if vertical_speed_m_s is not None and abs(vertical_speed_m_s) > params.max_vertical_speed_m_s:
        return False
    f = params.motor_curve_factor
    c_hover = 1.0 / est.theta
    return all(abs(thrust_curve(u, f) / c_hover - 1.0) <= params.max_offset_from_hover
               for u in (applied, commanded))
