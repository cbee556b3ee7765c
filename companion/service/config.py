"""Configuration of the onboard service: the `[service]` table and the whole companion config.

`CompanionConfig` is the shared `ControlConfig` (targets, camera, goal, gains, estimator,
vehicle, limits) plus `[service]`. Load it with `load_companion_config(path)`: every error is a
`ConfigError` naming the file and the key.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from companion.config import (
    ConfigError,
    ControlConfig,
    FiniteFloat,
    NonNegFloat,
    PositiveFloat,
    Section,
    load,
)
from companion.vision.config import VisionConfig

log = logging.getLogger(__name__)

__all__ = ["ServiceConfig", "HoverEstimatorConfig", "HoldConfig", "CompanionConfig",
           "load_companion_config", "ConfigError"]


class HoverEstimatorConfig(Section):
    """Online hover-thrust estimate from HIGHRES_IMU (an extension beyond the paper)."""

    enabled: bool = False  # on in the flight configs (companion_default.toml), off for the paper
    accel_noise_m_s2: PositiveFloat = 1.0
    process_noise_per_s: NonNegFloat = 1e-5
    initial_std: PositiveFloat = 0.1
    min_thrust_for_update: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.15
    # Learn only where the thrust model holds (docs/GAINS.md, the hover estimate): thrust in
    # effect and command within this relative thrust of hover, neither clipped nor
    # rate-limited, the vertical speed under max_vertical_speed_m_s, and settle_s after the
    # last sample that was not.
    max_offset_from_hover: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 0.25
    max_vertical_speed_m_s: PositiveFloat = 0.3
    settle_s: NonNegFloat = 0.5
    # Measure the accelerometer's z bias while resting on the ground disarmed (before
    # takeoff) and remove it from the flight samples.
    accel_bias_calibration: bool = True


class HoldConfig(Section):
    """The companion's closed-loop hold while it does not servo (docs/SAFETY.md 13): brake,
    then a PD per axis on LOCAL_POSITION_NED with an integral vertically."""

    vertical_omega_rad_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] = 1.5
    horizontal_omega_rad_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] = 1.0
    integral_time_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = 2.0
    brake_accel_m_s2: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 3.0
    stop_accel_m_s2: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 1.5
    max_tilt_deg: Annotated[float, Field(gt=0, lt=45, allow_inf_nan=False)] = 15.0


class ServiceConfig(Section):
    # MAVLink connection as users know it: udpin:127.0.0.1:14540 (loopback: only this
    # computer can reach the port), udpin:<interface address>:14540 for a real network link,
    # udpout:HOST:PORT, tcp:HOST:PORT, or a serial device (/dev/ttyAMA0) with `baud`.
    link_url: str = "udpin:127.0.0.1:14540"
    baud: Annotated[int, Field(gt=0)] = 921600
    source_system: Annotated[int, Field(ge=0, le=255)] = 0  # 0: the autopilot's system id
    source_component: Annotated[int, Field(ge=1, le=255)] = 191
    # Who the autopilot is: only these ids are ever taken for it (docs/SAFETY.md 4).
    autopilot_system_id: Annotated[int, Field(ge=1, le=255)] = 1
    autopilot_component_id: Annotated[int, Field(ge=1, le=255)] = 1
    # UDP: the address the autopilot sends from, "HOST:PORT"; empty: the source of its first
    # HEARTBEAT (signed, when signing is on). The link sends there only.
    autopilot_address: str = ""
    # MAVLink 2 signing (docs/SAFETY.md 5): a key file (32 bytes, owner-only) or a passphrase
    # (key = SHA-256 of it, as MAVProxy's `signing key`). Empty both: signing off.
    signing_key_file: str = ""
    signing_passphrase: str = ""
    # Refuse unsigned frames (but RADIO_STATUS, ADSB_VEHICLE, COLLISION); default: on
    # whenever a key is configured.
    signing_required: bool | None = None
    # Where the last signing timestamps are kept (owner-only); empty:
    # $XDG_STATE_HOME/ibvs/signing-state.json.
    signing_state_file: str = ""
    # Camera: sim://HOST:PORT (the stand-in), a device index, a V4L2 path, an RTSP/HTTP URL or
    # a video file.
    camera_source: str = "sim://127.0.0.1:5610"
    camera_open_timeout_s: PositiveFloat = 5.0
    debug_view_port: Annotated[int, Field(ge=0, le=65535)] = 0  # 0 = off, e.g. 8091
    # "realtime": the autopilot clock estimated from time stamps; "lockstep": paced by the
    # stand-in's tick markers (docs/LOCKSTEP.md).
    clock: Literal["realtime", "lockstep"] = "realtime"
    # Lockstep only: join as a pipelined peer, so the stand-in simulates the next tick while
    # we work on this one (about twice the speed on two cores; docs/LOCKSTEP.md).
    lockstep_pipelined: bool = True
    setpoint_rate_hz: Annotated[float, Field(ge=20, le=500, allow_inf_nan=False)] = 50.0
    # A gap between two setpoints sent longer than this is reported (STATUSTEXT, the flight
    # log, `ibvs status`): the watchdog of docs/SAFETY.md.
    setpoint_gap_warn_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] = 0.1
    attitude_rate_hz: Annotated[float, Field(ge=20, le=1000, allow_inf_nan=False)] = 100.0
    imu_rate_hz: Annotated[float, Field(ge=10, le=1000, allow_inf_nan=False)] = 100.0
    # Send each new frame's command at once (real time), besides the fixed-rate stream.
    setpoint_on_frame: bool = True
    # After requesting the streams, measure their rates this long and warn below 80 %.
    stream_check_s: Annotated[float, Field(ge=0.1, le=10, allow_inf_nan=False)] = 1.0
    telemetry_rate_hz: Annotated[float, Field(gt=0, le=50, allow_inf_nan=False)] = 10.0
    # Safety (docs/WIRE.md §4.5).
    engage_on_mode: bool = False
    heartbeat_timeout_s: PositiveFloat = 3.0
    attitude_timeout_s: PositiveFloat = 0.5
    targets_lost_timeout_s: PositiveFloat = 0.5
    failsafe_hover_s: NonNegFloat = 2.0
    failsafe_action: Literal["hold", "land"] = "hold"
    failsafe_retry_s: PositiveFloat = 2.0
    # Every input has an age limit: engaged with a newest camera frame older than this (a
    # dead, unplugged or stalled camera) is a failsafe like lost targets (docs/SAFETY.md).
    frame_timeout_s: PositiveFloat = 0.5
    # The runtime envelope (docs/SAFETY.md 12): engaged above this height over the point
    # where the servo started, climbing or descending faster than these (LOCAL_POSITION_NED),
    # or tilted over this (the attitude stream), is a failsafe. The approach never climbs
    # above its start (it flies down to a goal 1 m above the pattern) nor moves vertically
    # faster than approach.max_speed_vertical_m_s (1.5 m/s): these defaults stop a flight-away
    # within 2 m. The depth estimate's bounds are limits.min_depth_m / limits.max_depth_m.
    max_height_above_engagement_m: PositiveFloat = 1.0
    max_climb_rate_m_s: PositiveFloat = 2.5
    max_descent_rate_m_s: PositiveFloat = 2.5
    max_tilt_deg: Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)] = 40.0
    # Q's smallest eigenvalue below which the target geometry counts as singular. The depth
    # row of Q is about n (r/d)^2: 1.7e-3 for the default pattern at 12 m (the paper's run
    # reaches that), 3e-4 at about 29 m.
    q_min_eigenvalue: PositiveFloat = 3e-4
    # Heading: "hold" keeps the yaw at engagement; "fixed" flies `yaw_deg`.
    yaw_mode: Literal["hold", "fixed"] = "hold"
    yaw_deg: FiniteFloat = 0.0
    # Hover thrust: "config" uses vehicle.hover_thrust; "autopilot" reads MPC_THR_HOVER /
    # MOT_THST_HOVER at start-up (and falls back to the config value).
    hover_thrust_source: Literal["config", "autopilot"] = "config"
    motor_curve_factor: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.0
    hover_estimator: HoverEstimatorConfig = Field(default_factory=HoverEstimatorConfig)
    hold: HoldConfig = Field(default_factory=HoldConfig)
    # Trim compensation (an extension beyond the paper): the tilt of the thrust axis against
    # body z (motor mounting, CG offset), read from HIGHRES_IMU's sideways specific force in
    # steady flight, is cancelled in the command. The law alone leaves it as a position error.
    trim_compensation: bool = False
    trim_time_constant_s: PositiveFloat = 5.0
    trim_max_m_s2: PositiveFloat = 0.3
    # ArduPilot: ATC_ANGLE_BOOST divides the thrust by cos(tilt); with this on the companion
    # multiplies its thrust by cos(tilt) so the boost cancels (otherwise boost must be off).
    ardupilot_compensate_angle_boost: bool = False
    # Logs: a flight log and a .tlog per run under this directory (relative to the cwd).
    log_dir: str = "out/companion"
    tlog: bool = True
    log_flush_s: PositiveFloat = 1.0
    # Each log file (flight log, .tlog) is rotated when it reaches this size: NAME.1 .. NAME.N
    # keep the older parts, the oldest beyond `log_backups` is removed (docs/SAFETY.md).
    log_max_mb: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 256.0
    log_backups: Annotated[int, Field(ge=0, le=100)] = 3
    seed: Annotated[int, Field(ge=0)] = 0
    # Control socket (Unix, owner-only); empty: $XDG_RUNTIME_DIR/ibvs/companion.sock.
    control_socket: str = ""
    # Keys of the safe envelope (companion/safety_envelope.py, docs/SAFETY.md) this config may
    # leave, each named on purpose; every override in effect is logged at start-up.
    envelope_overrides: list[str] = Field(default_factory=list)

    @field_validator("envelope_overrides")
    @classmethod
    def _known_overrides(cls, names: list[str]) -> list[str]:
        from companion.safety_envelope import ENVELOPE, unknown_overrides

        unknown = unknown_overrides(names)
        if unknown:
            raise ValueError(f"not keys of the safe envelope: {unknown}; the keys are: "
                             f"{', '.join(ENVELOPE)}")
        return names

    @field_validator("autopilot_address")
    @classmethod
    def _host_port(cls, text: str) -> str:
        if text:
            host, sep, port = text.rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"{text!r}: give HOST:PORT, e.g. 127.0.0.1:14580")
        return text

    @model_validator(mode="after")
    def _one_signing_key(self) -> ServiceConfig:
        if self.signing_key_file and self.signing_passphrase:
            raise ValueError("give signing_key_file or signing_passphrase, not both")
        return self

    @field_validator("link_url")
    @classmethod
    def _known_url(cls, url: str) -> str:
        from companion.link.urls import ConnectionUrlError, parse_connection_url

        try:
            parse_connection_url(url)
        except (ConnectionUrlError, ValueError) as exc:
            raise ValueError(str(exc)) from None
        return url


class CompanionConfig(ControlConfig):
    service: ServiceConfig = Field(default_factory=ServiceConfig)
    vision: VisionConfig = Field(default_factory=VisionConfig)

    @model_validator(mode="after")
    def _rates(self) -> CompanionConfig:
        if self.service.setpoint_rate_hz < self.camera.rate_hz:
            raise ValueError(
                f"service.setpoint_rate_hz ({self.service.setpoint_rate_hz}) must be at least "
                f"the camera rate ({self.camera.rate_hz} Hz)"
            )
        return self

    @model_validator(mode="after")
    def _inside_the_safe_envelope(self) -> CompanionConfig:
        from companion.safety_envelope import refused

        outside = refused(self, self.service.envelope_overrides)
        if outside:
            raise ValueError(
                "; ".join(v.describe() for v in outside)
                + ". To fly outside it anyway, name the key in [service] envelope_overrides")
        return self


def load_companion_config(path: str | Path) -> CompanionConfig:
    """Load and validate a companion config; raises ConfigError naming file and key.

    A `camera.calibration_file` (OpenCV FileStorage YAML, ROS camera_info, TOML; relative to
    the config file) replaces the intrinsics given inline.
    """
    cfg = load(CompanionConfig, path)
    if cfg.camera.calibration_file:
        from companion.io.calibration import resolve_camera

        cfg = CompanionConfig.model_validate(
            {**dict(cfg), "camera": resolve_camera(cfg.camera, path)})  # envelope rechecked
    from companion.safety_envelope import violations

    for v in violations(cfg):  # only overridden ones are left: say so at every start
        log.warning("%s: safe envelope overridden: %s", path, v.describe())
    return cfg
