"""Validated configuration shared by the companion, the stand-in and the paper run.

TOML files; the defaults are in `CONFIG_DIR` (the source tree's `configs/`, shipped in the
wheel as `companion/configs/`). A file may pull in others with `include = ["a.toml", ...]`
(paths relative to the including file; later files and the including file win, tables are
merged key by key). Every error names the file, the dotted key and what is wrong, and is
raised as `ConfigError` (never a raw traceback from the parser or the validator).

Units live in key names (`radius_m`, `latency_ms`, `max_tilt_deg`). Angles are degrees at
this edge and radians everywhere inside the code.
"""

from __future__ import annotations

import math
import os
import stat
import sys
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MAX_CONFIG_BYTES = 1 << 20  # a config or calibration file is a few KiB; refuse anything huge


def _config_dir() -> Path:
    """The default configs: `companion/configs/` in an installed wheel (setup.py maps the
    top-level `configs/` there), else the source tree's `configs/` (a checkout or an editable
    install, where the package folder is the source folder)."""
    packaged = resources.files("companion") / "configs"
    if isinstance(packaged, Path) and packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parent.parent / "configs"


CONFIG_DIR = _config_dir()

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]


class ConfigError(ValueError):
    """A configuration file is unreadable, malformed or invalid. The message says where."""


class Section(BaseModel):
    """Base of every config table: unknown keys are errors (they are usually typos)."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


# ---------------------------------------------------------------------------------- targets


class Target(Section):
    name: str
    x_m: FiniteFloat
    y_m: FiniteFloat
    radius_m: PositiveFloat = 0.06
    # Colour as the renderer paints it and the detector looks for it: an RGB triple 0-255.
    rgb: Annotated[list[Annotated[int, Field(ge=0, le=255)]], Field(min_length=3, max_length=3)]


class TargetsConfig(Section):
    pattern_yaw_deg: FiniteFloat = 0.0
    blobs: Annotated[list[Target], Field(min_length=1)]

    @field_validator("blobs")
    @classmethod
    def _unique_names(cls, blobs: list[Target]) -> list[Target]:
        names = [b.name for b in blobs]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"target names must be unique, repeated: {sorted(dup)}")
        return blobs

    def points_inertial(self) -> np.ndarray:
        """Target centres in the inertial (NED) frame, shape (n, 3), on the floor z = 0."""
        yaw = math.radians(self.pattern_yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        pts = np.array([[b.x_m, b.y_m, 0.0] for b in self.blobs], dtype=float)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return pts @ rot.T


# ----------------------------------------------------------------------------------- camera


class MountConfig(Section):
    """Camera extrinsics relative to the default straight-down mount.

    The default mount has the optical axis along body +z (down), image right along body +y
    and image down along body -x (the top of the image looks forward). The roll/pitch/yaw
    here (degrees, body-frame intrinsic Z-Y-X) rotate that mount; the offset is the optical
    centre in the body frame.
    """

    roll_deg: FiniteFloat = 0.0
    pitch_deg: FiniteFloat = 0.0
    yaw_deg: FiniteFloat = 0.0
    offset_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])


class CameraConfig(Section):
    model: Literal["pinhole", "fisheye", "sphere"] = "fisheye"
    width_px: Annotated[int, Field(gt=0, le=8192)] = 640
    height_px: Annotated[int, Field(gt=0, le=8192)] = 480
    fx_px: PositiveFloat = 250.0
    fy_px: PositiveFloat = 250.0
    cx_px: FiniteFloat = 319.5
    cy_px: FiniteFloat = 239.5
    # OpenCV distortion: pinhole takes 4, 5, 8, 12 or 14 coefficients; fisheye exactly 4.
    distortion: list[FiniteFloat] = Field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    rate_hz: PositiveFloat = 25.0
    latency_ms: NonNegFloat = 0.0
    # Optional calibration file (OpenCV FileStorage YAML, ROS camera_info YAML or TOML);
    # when given, it overrides the intrinsics above. Relative to the config file.
    calibration_file: str | None = None
    mount: MountConfig = Field(default_factory=MountConfig)

    @model_validator(mode="after")
    def _distortion_count(self) -> CameraConfig:
        n = len(self.distortion)
        if self.model == "fisheye" and n != 4:
            raise ValueError(f"a fisheye camera takes exactly 4 distortion coefficients, got {n}")
        if self.model == "pinhole" and n not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"a pinhole camera takes 0, 4, 5, 8, 12 or 14 coefficients, got {n}")
        return self


# ------------------------------------------------------------------------------------- goal


class GoalConfig(Section):
    """Either a goal position over the pattern (NED, m) or the goal feature q*_A itself."""

    position_m: Vec3 | None = None
    q_star: Vec3 | None = None

    @model_validator(mode="after")
    def _exactly_one(self) -> GoalConfig:
        if (self.position_m is None) == (self.q_star is None):
            raise ValueError("give exactly one of goal.position_m or goal.q_star")
        if self.position_m is not None and self.position_m[2] >= 0:
            raise ValueError("goal.position_m must be above the floor (z < 0 in NED)")
        return self


# ------------------------------------------------------------------------------------ gains


class GainsConfig(Section):
    law: Literal["modified", "theorem41"] = "modified"
    k: PositiveFloat
    sigma: PositiveFloat
    c: PositiveFloat
    lambda_: Annotated[float, Field(ge=0, allow_inf_nan=False, alias="lambda")]


class EstimatorConfig(Section):
    dhat0_m: PositiveFloat = 2.0
    rhohat0: PositiveFloat = 1.0
    # How W is differenced: "inertial" rotates each frame's features by that frame's
    # attitude and differences in the inertial frame (docs/GAINS.md §6.5); "body" is the
    # paper's body-frame form with the gyro's Omega; "literal" is the body form with the
    # newest frame's Q (the most literal reading of the paper).
    flow: Literal["inertial", "body", "literal"] = "inertial"
    flow_lowpass_hz: NonNegFloat = 0.0  # 0 disables the low-pass
    # Protect rhohat from wind-up while the command saturates (an extension of the paper).
    freeze_adaptation_when_saturated: bool = False
    rhohat_min: PositiveFloat = 0.05
    rhohat_max: PositiveFloat = 20.0
    # Identify the input gain a = dhat/d from the IMU and the image flow while servoing and
    # set rhohat = 1/a once it is known (an extension of the paper, docs/GAINS.md 4a): a wrong
    # initial depth guess then no longer scales the loop gain.
    input_gain_from_imu: bool = False
    input_gain_window_s: PositiveFloat = 0.4
    input_gain_min_excitation: PositiveFloat = 0.05
    input_gain_reapply_change: PositiveFloat = 0.15  # a new estimate this far off is applied
    # Where W comes from: "differenced" (two frames' features, then the low-pass above) or
    # "imu" (an extension: a filter predicting W from the accelerometer between frames and
    # correcting it with each frame's features at its exposure time, docs/GAINS.md 7).
    flow_estimator: Literal["differenced", "imu"] = "differenced"
    # The filter's measurement noise: per ray and axis, rad (1 px is 1/f_px near the axis).
    flow_filter_ray_noise_rad: PositiveFloat = 0.004
    # The filter's trust in the accelerometer: A's uncertainty density, m/s^2 sqrt(s).
    flow_filter_accel_noise_m_s2: PositiveFloat = 0.5
    # The law on the frame replayed through the IMU to its arrival, not as it was exposed.
    flow_filter_predict_to_arrival: bool = False


class ApproachConfig(Section):
    """The approach reference (an extension beyond the paper, docs/SHAPING.md): the law tracks
    the feature of a straight flight from the engagement point to the goal, timed so that its
    own peaks stay `margin` of these limits. Off: the paper's fixed goal q*."""

    enabled: bool = False
    max_speed_horizontal_m_s: PositiveFloat = 2.0
    max_speed_vertical_m_s: PositiveFloat = 1.5
    max_acceleration_m_s2: PositiveFloat = 1.5
    margin: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 0.6
    min_duration_s: PositiveFloat = 1.0
    # The plan's peak tilt uses at most this fraction of the angle between the engagement
    # frame's outermost target and the image's edge (docs/SHAPING.md 2).
    field_fraction: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 0.6
    # rhohat = h / dhat when the plan is made, h the engagement height the rays give over the
    # configured pattern: the loop gain is then right from the start (docs/SHAPING.md 4).
    rhohat_from_plan: bool = False


class IntegralConfig(Section):
    """Integral action on the tracking error (an extension beyond the paper, docs/SHAPING.md
    5): constant disturbances (wind, trim, mass) leave no steady offset. Off: the paper's law."""

    enabled: bool = False
    gain: PositiveFloat = 2.0  # k_I; stable below g (k + c)(sigma l^2 + c k)
    limit: PositiveFloat = 3.0  # the largest correction of U, 1/s^2 (acceleration / height)


class DisturbanceObserverConfig(Section):
    """The unmodelled force from the accelerometer, subtracted from the command (an extension
    beyond the paper, docs/SHAPING.md 7): wind, gusts, a tilted thrust axis. It includes the
    trim, so with it on `service.trim_compensation` is not applied. Off: the paper's law."""

    enabled: bool = False
    time_constant_s: PositiveFloat = 0.3  # of the low-pass, well below the loop's ~0.7 s
    max_m_s2: PositiveFloat = 3.0  # the estimate's bound (about g tan 17 degrees)
    # Also along the thrust axis, against the thrust model (vertical drag and gusts, the
    # thrust the model gets wrong away from hover, where the hover estimate does not learn).
    vertical: bool = False
    # Horizontal lead over the autopilot's attitude pipeline, s (0: the plain low-pass).
    lead_s: NonNegFloat = 0.0


# ---------------------------------------------------------------------------------- vehicle


class VehicleConfig(Section):
    mass_kg: PositiveFloat = 1.0
    inertia_kg_m2: Vec3 = Field(default_factory=lambda: [0.011, 0.011, 0.021])
    # Normalized thrust (0..1) that holds the nominal mass in hover.
    hover_thrust: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = 0.5
    arm_length_m: PositiveFloat = 0.225
    motor_time_constant_ms: PositiveFloat = 30.0
    rotor_drag_per_s: NonNegFloat = 0.25
    max_thrust_per_motor_n: PositiveFloat | None = None  # default: from hover_thrust and mass

    def total_max_thrust_n(self, gravity: float = 9.80665) -> float:
        if self.max_thrust_per_motor_n is not None:
            return 4.0 * self.max_thrust_per_motor_n
        return self.mass_kg * gravity / self.hover_thrust


class LimitsConfig(Section):
    max_tilt_deg: Annotated[float, Field(gt=0, lt=80, allow_inf_nan=False)] = 25.0
    min_thrust: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.05
    max_thrust: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 0.9
    max_tilt_rate_deg_s: PositiveFloat = 180.0
    max_thrust_rate_per_s: PositiveFloat = 2.0
    min_depth_m: PositiveFloat = 0.3
    max_depth_m: PositiveFloat = 30.0

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.min_thrust >= self.max_thrust:
            raise ValueError("limits.min_thrust must be below limits.max_thrust")
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError("limits.min_depth_m must be below limits.max_depth_m")
        return self


class ControlConfig(Section):
    """The parts every consumer of the control law needs."""

    targets: TargetsConfig
    camera: CameraConfig = Field(default_factory=CameraConfig)
    goal: GoalConfig
    gains: GainsConfig
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)
    approach: ApproachConfig = Field(default_factory=ApproachConfig)
    integral: IntegralConfig = Field(default_factory=IntegralConfig)
    disturbance_observer: DisturbanceObserverConfig = Field(
        default_factory=DisturbanceObserverConfig)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)


# ----------------------------------------------------------------------------------- loading


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def read_toml(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a TOML file with its includes resolved. Raises ConfigError naming the file."""
    path = Path(path)
    if "\0" in str(path):
        raise ConfigError(f"{str(path)!r}: a file name cannot contain a NUL byte")
    resolved = path.resolve()
    if resolved in _seen:
        chain = " -> ".join(str(p) for p in (*_seen, resolved))
        raise ConfigError(f"{path}: include cycle: {chain}")
    try:
        data = tomllib.loads(read_small_file(path).decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a config file") from None
    except PermissionError:
        raise ConfigError(f"{path}: not readable (permission denied)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid TOML: nested too deeply") from None
    except ConfigError:
        raise
    except (OSError, ValueError) as exc:  # ELOOP, ENAMETOOLONG, a NUL in the name, ...
        raise ConfigError(f"{path}: cannot read it: {exc}") from None
    includes = data.pop("include", [])
    if isinstance(includes, str):
        includes = [includes]
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ConfigError(f"{path}: include: must be a list of file names")
    merged: dict[str, Any] = {}
    for inc in includes:
        merged = _merge(merged, read_toml(path.parent / inc, (*_seen, resolved)))
    merged = _merge(merged, data)
    merged.setdefault("_source", str(path))
    return merged


def read_small_file(path: Path, limit: int = MAX_CONFIG_BYTES) -> bytes:
    """The bytes of a regular file of at most `limit` bytes; ConfigError otherwise. A device,
    a FIFO or a huge file named by mistake (or by an `include`) would otherwise hang the
    reader or exhaust memory."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO must not block the open
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{path}: not a regular file")
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise ConfigError(f"{path}: larger than {limit // 1024} KiB: not a config file")
    return data


def format_validation_error(source: str, exc: ValidationError) -> str:
    lines = [f"{source}: invalid configuration:"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (a typo?)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        value = err.get("input")
        shown = "" if err["type"] in ("missing",) or isinstance(value, dict) else f" (got {value!r})"
        lines.append(f"  {key}: {msg}{shown}")
    return "\n".join(lines)


def validate(model: type[BaseModel], data: dict[str, Any], source: str = "<config>") -> Any:
    """Validate a plain dict against a schema; raise ConfigError naming file and key."""
    data = {k: v for k, v in data.items() if not k.startswith("_")}
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


def load(model: type[BaseModel], path: str | Path, *, ignore_extra: bool = True) -> Any:
    """Load `path` (with includes) and validate the tables `model` declares.

    With `ignore_extra`, top-level tables the model does not declare are dropped first, so
    one file can carry the companion's and the stand-in's sections side by side.
    """
    data = read_toml(path)
    source = str(path)
    if ignore_extra:
        data = {k: v for k, v in data.items() if k in model.model_fields or k in _aliases(model)}
    return validate(model, data, source)


def _aliases(model: type[BaseModel]) -> set[str]:
    return {f.alias for f in model.model_fields.values() if f.alias}


def load_control(path: str | Path) -> ControlConfig:
    return load(ControlConfig, path)
