"""The stand-in's configuration: `SimConfig` assembles every table `ibvs sim` reads.

Shared tables come from `companion.config` (targets, camera, vehicle, limits), the physics
and flight-control tables from `sim.physics.config`; the tables defined here are the
stand-in's own: `[autopilot]`, `[links]`, `[telemetry]`, `[faults]`, `[lockstep]`, `[log]`,
`[scenario]`, `[frames]`, `[camera_realism]`. Defaults: `configs/sim_default.toml`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from companion.config import (
    CONFIG_DIR,
    CameraConfig,
    FiniteFloat,
    LimitsConfig,
    NonNegFloat,
    PositiveFloat,
    Section,
    TargetsConfig,
    Vec3,
    VehicleConfig,
    load,
)
from companion.dialect import Dialect
from sim.physics.config import FlightControlConfig, PhysicsConfig

Port = Annotated[int, Field(ge=0, le=65535)]
Probability = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]

DEFAULT_CONFIG = CONFIG_DIR / "sim_default.toml"


class UdpLinkConfig(Section):
    """One UDP link: the stand-in binds `bind_port` and sends to `remote_host:remote_port`."""

    bind_port: Port
    remote_port: Port
    remote_host: str = "127.0.0.1"
    # PX4 stream profile of the link: "onboard" (API, high rates) or "normal" (GCS).
    profile: Literal["onboard", "normal"] = "onboard"
    enabled: bool = True


class LinksConfig(Section):
    bind_host: str = "127.0.0.1"
    api: UdpLinkConfig = Field(default_factory=lambda: UdpLinkConfig(
        bind_port=14580, remote_port=14540, profile="onboard"))
    gcs: UdpLinkConfig = Field(default_factory=lambda: UdpLinkConfig(
        bind_port=18570, remote_port=14550, profile="normal"))
    # ArduPilot SITL's SERIAL0 listener; 0 disables it. Only opened in the ArduPilot dialect.
    tcp_port: Port = 5760
    # A peer that has sent nothing for this long (wall clock) stops receiving traffic.
    peer_timeout_s: PositiveFloat = 10.0
    # Forward messages not addressed to the stand-in between links (as PX4 SITL does).
    forwarding: bool = True

    @field_validator("bind_host")
    @classmethod
    def _loopback(cls, host: str) -> str:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError("the stand-in binds to loopback only (127.0.0.1)")
        return host


class AutopilotConfig(Section):
    dialect: Dialect = Dialect.PX4
    sysid: Annotated[int, Field(ge=1, le=250)] = 1
    mav_type: Annotated[int, Field(ge=1, le=50)] = 2
    # False: no position messages, position modes unavailable (a vehicle without GPS).
    position_available: bool = True
    # ArduPilot stream profile: "mavproxy" (every group at 4 Hz) or "bare" (none).
    ap_streams: Literal["mavproxy", "bare"] = "mavproxy"
    # Parameter overrides at start, by name (values in the parameter's own units).
    params: dict[str, float] = Field(default_factory=dict)
    # ArduPilot's throttle stick (PWM) until an RC_CHANNELS_OVERRIDE moves it: what its
    # LOITER, ALT_HOLD and POSHOLD read as a climb rate (sim/autopilot/sticks.py). None: the
    # dialect's calibration (ArduCopter SITL without a transmitter: 1000, stick down).
    rc_throttle_pwm: Annotated[float, Field(ge=800, le=2200, allow_inf_nan=False)] | None = None
    # LOCAL_POSITION_NED's origin: the pattern frame's (the demo and the follow camera read
    # it as the pattern frame), or the spawn point, where both real SITLs put it.
    local_origin: Literal["pattern", "spawn"] = "pattern"


class TelemetryConfig(Section):
    """Per-profile rate overrides, message name -> Hz (0 disables), e.g. ATTITUDE = 250."""

    onboard: dict[str, NonNegFloat] = Field(default_factory=dict)
    normal: dict[str, NonNegFloat] = Field(default_factory=dict)
    # The streams' timing as a real autopilot's (sim/mavlink_io/stream_timing.py; off by
    # default, seeded): each streamed message held by a half-normal delay of this scale
    # (ms), and with this probability per message the link stalls for `stall_ms`.
    jitter_ms: NonNegFloat = 0.0
    stall_probability: Probability = 0.0
    stall_ms: NonNegFloat = 0.0


class FaultsConfig(Section):
    """Faults on demand; every one defaults to off."""

    # MAVLink: probability that a packet is lost (each direction), and extra latency of
    # outgoing packets (fixed + uniform jitter), simulated milliseconds.
    mavlink_loss: Probability = 0.0
    mavlink_delay_ms: NonNegFloat = 0.0
    mavlink_jitter_ms: NonNegFloat = 0.0
    # Camera: probability that a frame is dropped (never published).
    frame_drop: Probability = 0.0
    # Occlusion: blob names hidden from the camera during [start, end) s of simulated time.
    occlude_blobs: list[str] = Field(default_factory=list)
    occlude_start_s: NonNegFloat = 0.0
    occlude_end_s: NonNegFloat = 0.0
    # A camera that dies: no frame is exposed from this simulated time on (the frame stream
    # stays open and, in lockstep, keeps its tick records: a dead, unplugged or stalled camera
    # behind a live connection). None: never.
    camera_stop_s: NonNegFloat | None = None
    # A pre-arm check that fails with this text (empty: none).
    prearm_failure: str = ""
    # Wire-protocol faults for testing clients (docs/WIRE.md §6.4):
    # commands (MAV_CMD ids) executed but never acknowledged;
    no_ack_commands: list[Annotated[int, Field(ge=0, le=65535)]] = Field(default_factory=list)
    # commands not executed, answered with this MAV_RESULT instead ("400" = 4: FAILED);
    forced_results: dict[str, Annotated[int, Field(ge=0, le=9)]] = Field(default_factory=dict)
    # every COMMAND_ACK addressed to 99/99 instead of the requester (clients must ignore it);
    ack_wrong_target: bool = False
    # how long the setpoint stream must exist before OFFBOARD is accepted (PX4: 1 s);
    offboard_min_stream_s: NonNegFloat = 1.0
    # no HEARTBEAT during [start, end) s of simulated time (clients declare the link lost);
    heartbeat_gap_start_s: NonNegFloat = 0.0
    heartbeat_gap_end_s: NonNegFloat = 0.0
    # message names never sent (e.g. ["HOME_POSITION"]), and MAVLink 1 framing only
    # (messages with ids > 255 then cannot be sent at all);
    suppress_messages: list[str] = Field(default_factory=list)
    mavlink1_only: bool = False
    # no answer at all to MAVLink-FTP (MAVProxy then waits ~11 s before PARAM_REQUEST_LIST).
    silent_ftp: bool = False

    @field_validator("forced_results")
    @classmethod
    def _command_ids(cls, v: dict[str, int]) -> dict[str, int]:
        for key in v:
            if not key.isdigit() or int(key) > 65535:
                raise ValueError(f"faults.forced_results keys are MAV_CMD ids, got {key!r}")
        return v

    @field_validator("suppress_messages")
    @classmethod
    def _message_names(cls, v: list[str]) -> list[str]:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        for name in v:
            if getattr(mavlink, f"MAVLINK_MSG_ID_{name.upper()}", None) is None:
                raise ValueError(f"faults.suppress_messages: unknown MAVLink message {name!r}")
        return [n.upper() for n in v]

    @model_validator(mode="after")
    def _window(self) -> FaultsConfig:
        if self.occlude_blobs and self.occlude_end_s <= self.occlude_start_s:
            raise ValueError("faults.occlude_end_s must be after faults.occlude_start_s")
        if self.heartbeat_gap_end_s < self.heartbeat_gap_start_s:
            raise ValueError("faults.heartbeat_gap_end_s must not be before its start")
        return self


class LockstepConfig(Section):
    tick_ms: Annotated[int, Field(ge=1, le=1000)] = 20
    wait_for_peers: Annotated[int, Field(ge=0, le=16)] = 0
    join_timeout_s: PositiveFloat = 30.0
    peer_timeout_s: PositiveFloat = 5.0
    # Also wait, at each tick, until every frame client holds the tick's frames before the
    # marker goes out: only for a peer that reads frames without the stream's tick records
    # (docs/LOCKSTEP.md). Off: the peer waits for what it needs, the stand-in goes on.
    flush_frames: bool = False


class LogConfig(Section):
    dir: str = "out/sim"
    # One ground-truth row every this many physics steps (1 = every step; 4 = 100 Hz).
    truth_every_steps: Annotated[int, Field(ge=1, le=10000)] = 4
    enabled: bool = True


class ScenarioConfig(Section):
    spawn_ned_m: Vec3 = Field(default_factory=lambda: [2.0, 1.5, 0.0])
    spawn_yaw_deg: FiniteFloat = 0.0

    @field_validator("spawn_ned_m")
    @classmethod
    def _on_or_above_floor(cls, v: list[float]) -> list[float]:
        if v[2] > 0:
            raise ValueError("scenario.spawn_ned_m z must be <= 0 (on or above the floor)")
        return v


class FramesConfig(Section):
    """Where camera frames go: the frame server and the MJPEG live view (0 disables), and how
    the frame server sends them: "raw" pixels, or "mjpeg", one JPEG per frame at
    `jpeg_quality` as a USB camera delivers them (docs/FRAME_PROTOCOL.md)."""

    port: Port = 5610
    mjpeg_port: Port = 8090
    noise_std: NonNegFloat = 2.0
    enabled: bool = True
    encoding: Literal["raw", "mjpeg"] = "raw"
    jpeg_quality: Annotated[int, Field(ge=1, le=100)] = 80


class DistractorConfig(Section):
    """A patch on the floor in one of the targets' colours, away from the pattern: a round
    blob (`length_m` 0) or a strip of tape from (x_m, y_m) `length_m` long at `yaw_deg`."""

    # the colour of `[targets] blobs[colour_of]` (modulo their count: any layout has one)
    colour_of: Annotated[int, Field(ge=0)] = 0
    x_m: FiniteFloat
    y_m: FiniteFloat
    radius_m: PositiveFloat = 0.1  # a blob's radius, or half a strip's width
    length_m: NonNegFloat = 0.0
    yaw_deg: FiniteFloat = 0.0


class ShadowConfig(Section):
    """A soft shadow on the floor (and whatever lies on it): a disc of `radius_m` about
    (x_m, y_m) whose light falls to 1 - `depth`, over an edge `softness_m` wide."""

    x_m: FiniteFloat
    y_m: FiniteFloat
    radius_m: PositiveFloat
    depth: Annotated[float, Field(ge=0, le=0.95, allow_inf_nan=False)] = 0.4
    softness_m: PositiveFloat = 0.05


def _default_distractors() -> list[DistractorConfig]:
    return [DistractorConfig(colour_of=0, x_m=0.9, y_m=-0.7, radius_m=0.1),
            DistractorConfig(colour_of=3, x_m=-0.8, y_m=0.55, radius_m=0.025,
                             length_m=0.45, yaw_deg=30.0)]


class CameraRealismConfig(Section):
    """What a real USB camera over a real floor adds to the ideal render (docs/CAMERA.md).

    `enabled` false: the ideal camera, exactly as rendered without this table. Each defect
    switches off by its own key (0, "plain" or an empty list)."""

    enabled: bool = True
    # exposure: the scene integrated over this long while the vehicle moves (motion blur);
    # the frame's exposure_us is the middle of it (of the middle row, rolling shutter)
    exposure_ms: Annotated[float, Field(ge=0, le=40, allow_inf_nan=False)] = 8.0
    # rolling shutter: each row starts this much after the one above (0: global shutter)
    line_time_us: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 25.0
    # sub-exposures: one per `blur_step_px` of motion, at most `max_subframes`
    blur_step_px: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 1.0
    max_subframes: Annotated[int, Field(ge=1, le=64)] = 16
    # optics: defocus (Gaussian sigma, px), vignetting (fall-off at the corners), a lighting
    # gradient across the image, a white-balance cast (RGB gains)
    defocus_px: Annotated[float, Field(ge=0, le=5, allow_inf_nan=False)] = 0.7
    vignette: Annotated[float, Field(ge=0, le=0.9, allow_inf_nan=False)] = 0.35
    gradient: Annotated[float, Field(ge=0, le=0.5, allow_inf_nan=False)] = 0.1
    white_balance_rgb: Vec3 = Field(default_factory=lambda: [1.05, 1.0, 0.93])
    # sensor noise in output grey levels: signal-independent (read) and shot noise at
    # mid-grey (it grows as the square root of the light)
    read_noise_dn: Annotated[float, Field(ge=0, le=20, allow_inf_nan=False)] = 1.5
    shot_noise_dn: Annotated[float, Field(ge=0, le=20, allow_inf_nan=False)] = 2.0
    # the floor: "concrete", "wood", "carpet" or "plain"; texel size (m); its own seed
    floor: Literal["plain", "concrete", "wood", "carpet"] = "concrete"
    floor_texel_m: Annotated[float, Field(ge=0.001, le=0.05, allow_inf_nan=False)] = 0.01
    floor_seed: Annotated[int, Field(ge=0)] = 0
    distractors: list[DistractorConfig] = Field(default_factory=_default_distractors)
    shadows: list[ShadowConfig] = Field(default_factory=list)
    # timing, from the exposure's middle to arrival: camera.latency_ms plus a uniform jitter
    # of +-latency_jitter_ms; a frame is late by late_frame_ms with late_frame_probability,
    # lost with drop_probability (the stand-in's USB; faults.frame_drop comes on top)
    latency_jitter_ms: NonNegFloat = 3.0
    late_frame_probability: Probability = 0.02
    late_frame_ms: NonNegFloat = 25.0
    drop_probability: Probability = 0.005

    @field_validator("white_balance_rgb")
    @classmethod
    def _gains(cls, v: list[float]) -> list[float]:
        if not all(0.5 <= g <= 2.0 for g in v):
            raise ValueError(f"camera_realism.white_balance_rgb gains must be 0.5-2, got {v}")
        return v


class SigningConfig(Section):
    """MAVLink 2 signing (docs/WIRE.md §5): off unless a key is given here or by SETUP_SIGNING.

    Give the 32-byte key as 64 hex digits, or a passphrase (key = SHA-256 of it, as MAVProxy's
    `signing key <passphrase>`). Whether unsigned frames are still accepted is PX4's
    MAV_SIGN_CFG parameter (0 accept, 1/2 require); ArduPilot requires them once keyed.
    """

    key_hex: str = ""
    passphrase: str = ""

    @model_validator(mode="after")
    def _one_key(self) -> SigningConfig:
        if self.key_hex and self.passphrase:
            raise ValueError("give signing.key_hex or signing.passphrase, not both")
        if self.key_hex:
            try:
                key = bytes.fromhex(self.key_hex)
            except ValueError:
                raise ValueError("signing.key_hex must be hexadecimal digits") from None
            if len(key) != 32:
                raise ValueError(f"signing.key_hex must be 64 hex digits (32 bytes), got "
                                 f"{len(self.key_hex)}")
        return self

    def key(self) -> bytes | None:
        if self.key_hex:
            return bytes.fromhex(self.key_hex)
        if self.passphrase:
            import hashlib

            return hashlib.sha256(self.passphrase.encode()).digest()
        return None


class SimConfig(Section):
    targets: TargetsConfig
    camera: CameraConfig = Field(default_factory=CameraConfig)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    physics: PhysicsConfig = Field(default_factory=PhysicsConfig)
    flight_control: FlightControlConfig = Field(default_factory=FlightControlConfig)
    autopilot: AutopilotConfig = Field(default_factory=AutopilotConfig)
    links: LinksConfig = Field(default_factory=LinksConfig)
    telemetry: TelemetryConfig = Field(default_factory=TelemetryConfig)
    faults: FaultsConfig = Field(default_factory=FaultsConfig)
    lockstep: LockstepConfig = Field(default_factory=LockstepConfig)
    log: LogConfig = Field(default_factory=LogConfig)
    scenario: ScenarioConfig = Field(default_factory=ScenarioConfig)
    frames: FramesConfig = Field(default_factory=FramesConfig)
    camera_realism: CameraRealismConfig = Field(default_factory=CameraRealismConfig)
    signing: SigningConfig = Field(default_factory=SigningConfig)


# What each autopilot's inner loops do where a key is left unset (None), identified against
# its SITL with `python -m sim.identification` (docs/STANDIN.md "Calibrated against the real
# autopilots": the source of each value). Always applied: it is the autopilot's behaviour.
AUTOPILOT_CALIBRATION: dict[Dialect, dict[str, dict[str, float]]] = {
    # ArduCopter 4.7.0-dev SITL, Tools/autotest/default_params/copter.parm (RC input at
    # throttle 1000 until something sends RC)
    Dialect.ARDUPILOT: {"flight_control": {"attitude_input_tc_s": 0.19, "setpoint_delay_ms": 10.0,
                                           "collective_limit": 0.925},
                        "autopilot": {"rc_throttle_pwm": 1000.0}},
    # PX4 SIH, the PX4 tree of docs/SITL.md
    Dialect.PX4: {"flight_control": {"attitude_input_tc_s": 0.28, "setpoint_delay_ms": 50.0}},
}

# The airframe each SITL simulates (its motors and drag), applied only with
# `[physics] airframe = "sitl"`: to compare the stand-in with that SITL flight for flight. The
# default airframe is the stand-in's own vehicle (configs/vehicle_default.toml): a SITL's
# airframe is a simulator's model, not the vehicle the companion flies (PX4 SIH's 1.0 /s of
# drag is four times a real quad's rotor drag).
SITL_AIRFRAME: dict[Dialect, dict[str, dict[str, float]]] = {
    # ArduCopter SITL, --model quad (hovering at 0.363)
    Dialect.ARDUPILOT: {"physics": {"motor_time_constant_ms": 8.0, "vertical_drag_per_s": 0.46,
                                    "rotor_drag_per_s": 0.25, "hover_thrust": 0.363}},
    # PX4 SIH, airframe 10040_sihsim_quadx (1 kg, 5 N per rotor: hovering at 0.490)
    Dialect.PX4: {"physics": {"motor_time_constant_ms": 45.0, "vertical_drag_per_s": 1.0,
                              "rotor_drag_per_s": 1.0, "hover_thrust": 0.490,
                              "collective_time_constant_ms": 15.0}},
}


def calibrated(cfg: SimConfig) -> SimConfig:
    """`cfg` with every calibrated key left unset filled: its autopilot's inner loops, and
    with `physics.airframe = "sitl"` its SITL's airframe."""
    tables = [AUTOPILOT_CALIBRATION[cfg.autopilot.dialect]]
    if cfg.physics.airframe == "sitl":
        tables.append(SITL_AIRFRAME[cfg.autopilot.dialect])
    changes = {}
    for calibration in tables:
        for section, values in calibration.items():
            table = changes.get(section, getattr(cfg, section))
            unset = {k: v for k, v in values.items() if getattr(table, k) is None}
            if unset:
                changes[section] = table.model_copy(update=unset)
    return cfg.model_copy(update=changes) if changes else cfg


def load_sim_config(path: str | Path | None = None) -> SimConfig:
    """Load a stand-in config (default `configs/sim_default.toml`); raises ConfigError."""
    return load(SimConfig, DEFAULT_CONFIG if path is None else path)


def updated(cfg: SimConfig, **sections) -> SimConfig:
    """A copy of `cfg` with some tables' keys replaced, e.g. updated(c, links={"tcp_port": 0})."""
    data = cfg.model_dump(by_alias=True)
    for name, changes in sections.items():
        data[name] = {**data[name], **changes}
    return SimConfig.model_validate(data)
