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

    def __post_init__(self) -> None:
        if not (self.accel_noise_m_s2 > 0 and self.process_noise_per_s >= 0 and self.initial_std > 0):
            raise CoreError("hover estimator noises must be positive")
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
) -> HoverThrustEstimate:
    """One accelerometer sample: propagate the motor lag and theta, then correct.

    `commanded_thrust` is the normalized thrust last sent (held since the previous sample);
    `specific_force_z_m_s2` is HIGHRES_IMU zacc (FRD, about -9.81 in hover). Samples taken
    on the ground, at low thrust, or that are not finite only advance the time.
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
