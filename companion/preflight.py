"""Pre-flight checks as pure functions: measurements in, findings in a pilot's words out.

`ibvs check` (companion/cli_commands/check.py) gathers the measurements: the autopilot link,
the stream rates, the parameters the companion depends on, the camera, its calibration,
the blobs and the margin of each target's colour range to its surroundings; these functions
judge them. Nothing here does I/O, so every rule is unit-tested.

Parameters and why they matter (see deploy/README.md for the values to set):

PX4
- COM_OF_LOSS_T (s): how long PX4 flies on the last setpoint after the companion's stream
  stops. Too long = the vehicle keeps a stale attitude command for that long; too short =
  ordinary scheduling jitter triggers the failsafe. Accepted 0.2 .. 2.0 s (PX4 default 1.0).
- COM_OBL_RC_ACT: what PX4 does when the stream is lost. Terminate (6) and Disarm (7) drop the
  vehicle; Manual/Stabilized (2) needs a pilot on the sticks. These are refused. Position (0),
  Hold (5) and Return (3) need a position estimate, which this companion does not give PX4
  (it flies without position): without one PX4 degrades, so they are warnings; Land (4) is
  the recommended value.
- MPC_THR_HOVER: PX4's own hover thrust; far from the companion's configured hover value
  means one of the two is wrong (the law cannot reject a constant force error).

ArduPilot
- GUID_OPTIONS bit 3 (value 8): SET_ATTITUDE_TARGET.thrust is a thrust. Without it ArduPilot
  reads it as a climb-rate demand and the companion's thrust would make it climb or sink.
  Refused unless set.
- GUID_TIMEOUT (s): how long GUIDED_NOGPS keeps the last target before levelling. Accepted
  0.1 .. 3.0 s (default 3.0).
- ATC_ANGLE_BOOST: divides the thrust by cos(tilt). The companion's thrust already carries
  the tilt, so boost must be off (0), unless the companion is configured to compensate it
  (service.ardupilot_compensate_angle_boost).
- MOT_THST_HOVER: as MPC_THR_HOVER.

Both: the autopilot's system id (PX4 `MAV_SYS_ID`, ArduCopter 4.7 `MAV_SYSID`, until 4.6
`SYSID_THISMAV`) must be the one `service.autopilot_system_id` pins, or the companion never
takes it for its autopilot. With `service.hover_thrust_source = "autopilot"` the companion
flies with the autopilot's hover value, so only its plausibility is checked.

The blobs: on the ground the camera looks at the floor from its mounting height, and the
pattern is seldom in view (the vehicle rests beside it, or on top of it where a SITL's
local origin is the pattern's); missing blobs on the ground are a warning, in the air a
failure.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from companion.dialect import Dialect
from companion.vision.colour_calibration import TargetMargin, assess, describe_margin

Severity = Literal["ok", "warn", "fail"]

PX4_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER")
ARDUPILOT_PARAMS = ("GUID_OPTIONS", "GUID_TIMEOUT", "ATC_ANGLE_BOOST", "MOT_THST_HOVER")

COM_OF_LOSS_T_RANGE_S = (0.2, 2.0)
GUID_TIMEOUT_RANGE_S = (0.1, 3.0)
HOVER_THRUST_RANGE = (0.1, 0.8)
HOVER_MISMATCH = 0.1  # |autopilot hover - config hover| above this is suspicious
GUID_OPTIONS_THRUST_BIT = 8

PX4_OBL_ACTIONS = {0: "Position", 1: "Altitude", 2: "Manual/Stabilized", 3: "Return",
                   4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}


@dataclass(frozen=True)
class Finding:
    area: str  # "link", "streams", "params", "camera", "calibration", "blobs", "colours"
    severity: Severity
    message: str  # what is the case, in words a pilot understands
    fix: str = ""  # what to do about it

    def line(self) -> str:
        tag = {"ok": "OK  ", "warn": "WARN", "fail": "FAIL"}[self.severity]
        text = f"{tag} {self.area:<11} {self.message}"
        if self.fix and self.severity != "ok":
            text += f"\n     {'':<11} -> {self.fix}"
        return text


def failed(findings: Iterable[Finding]) -> bool:
    return any(f.severity == "fail" for f in findings)


# ---------------------------------------------------------------------------------- link


def check_heartbeat(dialect: Dialect | None, system_id: int | None, mode_label: str | None,
                    armed: bool | None, system_status: str | None,
                    heartbeat_age_s: float) -> list[Finding]:
    """The autopilot was found and is alive and healthy."""
    if dialect is None:
        return [Finding("link", "fail", "no autopilot heard",
                        "check the cable / port / baud rate and that the autopilot is on")]
    out = [Finding("link", "ok", f"{dialect.label} autopilot, system {system_id}, "
                                 f"mode {mode_label}, {'ARMED' if armed else 'disarmed'}")]
    if not math.isfinite(heartbeat_age_s) or heartbeat_age_s > 3.0:
        out.append(Finding("link", "fail",
                           f"the autopilot's heartbeat stopped ({heartbeat_age_s:.1f} s ago)",
                           "the link is unreliable: check wiring and baud rate"))
    elif heartbeat_age_s > 1.5:
        out.append(Finding("link", "warn", f"heartbeat is late ({heartbeat_age_s:.1f} s)"))
    if system_status in ("CRITICAL", "EMERGENCY", "FLIGHT_TERMINATION"):
        out.append(Finding("link", "fail", f"the autopilot reports {system_status}",
                           "read its messages on the ground station and fix the failure"))
    if armed:
        out.append(Finding("link", "warn", "the vehicle is ARMED during the pre-flight check"))
    return out


SYSTEM_ID_PARAM = {Dialect.PX4: "MAV_SYS_ID", Dialect.ARDUPILOT: "MAV_SYSID"}


def check_system_id(dialect: Dialect, found: int, pinned: int) -> list[Finding]:
    """The autopilot's system id against the one the companion pins."""
    name = SYSTEM_ID_PARAM[dialect]
    if found == pinned:
        return [Finding("params", "ok", f"{name} = {found} (service.autopilot_system_id)")]
    return [Finding("params", "fail",
                    f"the autopilot is system {found} ({name}) but the companion takes only "
                    f"system {pinned} for its autopilot (service.autopilot_system_id)",
                    f"set {name} = {pinned} on the autopilot, or service.autopilot_system_id "
                    f"= {found}")]


def check_link_quality(counters: Mapping[str, int]) -> list[Finding]:
    received = max(1, int(counters.get("received", 0)))
    bad = int(counters.get("bad_crc", 0)) + int(counters.get("garbage", 0))
    if bad > 0.05 * received:
        return [Finding("link", "warn",
                        f"{bad} corrupted packets for {received} good ones",
                        "check the serial cable and the baud rate on both ends")]
    return []


# ------------------------------------------------------------------------------- streams


@dataclass(frozen=True)
class StreamSample:
    name: str
    requested_hz: float
    measured_hz: float
    accepted: bool | None = None  # the SET_MESSAGE_INTERVAL answer; None = not requested


def check_streams(samples: Sequence[StreamSample], min_fraction: float = 0.8) -> list[Finding]:
    out = []
    for s in samples:
        if s.accepted is False:
            out.append(Finding("streams", "fail",
                               f"the autopilot refused to send {s.name} at {s.requested_hz:g} Hz",
                               "update the firmware or check the MAVLink port's stream settings"))
        elif s.measured_hz <= 0:
            out.append(Finding("streams", "fail", f"no {s.name} is arriving",
                               f"the companion needs {s.name} at {s.requested_hz:g} Hz"))
        elif s.measured_hz < min_fraction * s.requested_hz:
            out.append(Finding("streams", "fail",
                               f"{s.name} arrives at {s.measured_hz:.0f} Hz, "
                               f"{s.requested_hz:g} Hz needed",
                               "raise the link's baud rate / bandwidth, or lower the rates "
                               "in the config"))
        else:
            out.append(Finding("streams", "ok", f"{s.name} at {s.measured_hz:.0f} Hz "
                                                f"(asked {s.requested_hz:g})"))
    return out


# ------------------------------------------------------------------------------- params


def _missing(name: str) -> Finding:
    return Finding("params", "fail", f"could not read {name} from the autopilot",
                   "this firmware may be too old or too new for the companion; read the "
                   "parameter on the ground station")


def _hover(name: str, value: float, config_hover: float | None) -> list[Finding]:
    lo, hi = HOVER_THRUST_RANGE
    if not (math.isfinite(value) and lo <= value <= hi):
        return [Finding("params", "fail",
                        f"{name} = {value:g} is not a plausible hover thrust ({lo}..{hi})",
                        f"calibrate the hover thrust and set {name}")]
    if config_hover is not None and abs(value - config_hover) > HOVER_MISMATCH:
        return [Finding("params", "warn",
                        f"{name} = {value:.2f} but the companion config says hover at "
                        f"{config_hover:.2f}",
                        "one of the two is wrong: a wrong hover value makes the vehicle "
                        "climb or sink (enable the hover estimator or fix vehicle.hover_thrust)")]
    return [Finding("params", "ok", f"{name} = {value:.2f}")]


def check_px4_params(values: Mapping[str, float | int | None], *,
                     config_hover: float | None = None,
                     position_available: bool = False) -> list[Finding]:
    out: list[Finding] = []
    loss = values.get("COM_OF_LOSS_T")
    if loss is None:
        out.append(_missing("COM_OF_LOSS_T"))
    else:
        lo, hi = COM_OF_LOSS_T_RANGE_S
        if not lo <= float(loss) <= hi:
            out.append(Finding(
                "params", "fail",
                f"COM_OF_LOSS_T = {float(loss):g} s: PX4 would notice the companion's loss "
                + ("too late" if float(loss) > hi else "on ordinary jitter"),
                f"set COM_OF_LOSS_T between {lo} and {hi} s (1.0 recommended)"))
        else:
            out.append(Finding("params", "ok",
                               f"COM_OF_LOSS_T = {float(loss):g} s (offboard loss timeout)"))
    act = values.get("COM_OBL_RC_ACT")
    if act is None:
        out.append(_missing("COM_OBL_RC_ACT"))
    else:
        a = int(act)
        name = PX4_OBL_ACTIONS.get(a, f"unknown action {a}")
        if a in (6, 7):
            out.append(Finding("params", "fail",
                               f"COM_OBL_RC_ACT = {a} ({name}): if the companion stops, the "
                               "motors stop and the vehicle falls",
                               "set COM_OBL_RC_ACT = 4 (Land)"))
        elif a == 2 or a not in PX4_OBL_ACTIONS:
            out.append(Finding("params", "fail",
                               f"COM_OBL_RC_ACT = {a} ({name}): without a pilot on the sticks "
                               "the vehicle is uncontrolled after a companion loss",
                               "set COM_OBL_RC_ACT = 4 (Land)"))
        elif a in (0, 3, 5) and not position_available:
            out.append(Finding("params", "warn",
                               f"COM_OBL_RC_ACT = {a} ({name}) needs a position estimate, and "
                               "the autopilot reports none: PX4 will fall back to Land/Descend",
                               "set COM_OBL_RC_ACT = 4 (Land) to make that explicit"))
        else:
            out.append(Finding("params", "ok",
                               f"COM_OBL_RC_ACT = {a} ({name} on companion loss)"))
    hover = values.get("MPC_THR_HOVER")
    out.extend([_missing("MPC_THR_HOVER")] if hover is None else
               _hover("MPC_THR_HOVER", float(hover), config_hover))
    return out


def ardupilot_engage_blockers(guid_options: int | None, angle_boost: int | None,
                              compensate_angle_boost: bool = False) -> list[str]:
    """Why the companion must refuse to fly ArduPilot in GUIDED_NOGPS ([] = fine)."""
    reasons = []
    if guid_options is None:
        reasons.append("GUID_OPTIONS could not be read")
    elif not int(guid_options) & GUID_OPTIONS_THRUST_BIT:
        reasons.append(f"GUID_OPTIONS = {int(guid_options)} lacks bit 3 (8): ArduPilot would "
                       "read the thrust as a climb rate")
    if angle_boost is None:
        reasons.append("ATC_ANGLE_BOOST could not be read")
    elif int(angle_boost) != 0 and not compensate_angle_boost:
        reasons.append("ATC_ANGLE_BOOST is on: ArduPilot would boost thrust the companion "
                       "already tilted (set it to 0 or enable "
                       "service.ardupilot_compensate_angle_boost)")
    return reasons


def check_ardupilot_params(values: Mapping[str, float | int | None], *,
                           config_hover: float | None = None,
                           compensate_angle_boost: bool = False) -> list[Finding]:
    out: list[Finding] = []
    opts = values.get("GUID_OPTIONS")
    if opts is None:
        out.append(_missing("GUID_OPTIONS"))
    elif not int(opts) & GUID_OPTIONS_THRUST_BIT:
        out.append(Finding("params", "fail",
                           f"GUID_OPTIONS = {int(opts)}: ArduPilot would read the companion's "
                           "thrust as a climb-rate demand",
                           f"set GUID_OPTIONS = {int(opts) | GUID_OPTIONS_THRUST_BIT} "
                           "(adds bit 3, value 8)"))
    else:
        out.append(Finding("params", "ok", f"GUID_OPTIONS = {int(opts)} (thrust is thrust)"))
    timeout = values.get("GUID_TIMEOUT")
    if timeout is None:
        out.append(_missing("GUID_TIMEOUT"))
    else:
        lo, hi = GUID_TIMEOUT_RANGE_S
        if not lo <= float(timeout) <= hi:
            out.append(Finding("params", "fail",
                               f"GUID_TIMEOUT = {float(timeout):g} s: ArduPilot would keep a "
                               "stale attitude too long after a companion loss"
                               if float(timeout) > hi else
                               f"GUID_TIMEOUT = {float(timeout):g} s is shorter than link jitter",
                               f"set GUID_TIMEOUT between {lo} and {hi} s (1.0 recommended)"))
        else:
            out.append(Finding("params", "ok", f"GUID_TIMEOUT = {float(timeout):g} s"))
    boost = values.get("ATC_ANGLE_BOOST")
    if boost is None:
        out.append(_missing("ATC_ANGLE_BOOST"))
    elif int(boost) != 0 and not compensate_angle_boost:
        out.append(Finding("params", "fail",
                           "ATC_ANGLE_BOOST is on: ArduPilot would add thrust in a tilt that "
                           "the companion's thrust already carries (the vehicle climbs)",
                           "set ATC_ANGLE_BOOST = 0, or service.ardupilot_compensate_angle_boost"
                           " = true"))
    else:
        state = "off" if int(boost) == 0 else "on, compensated by the companion"
        out.append(Finding("params", "ok", f"ATC_ANGLE_BOOST {state}"))
    hover = values.get("MOT_THST_HOVER")
    out.extend([_missing("MOT_THST_HOVER")] if hover is None else
               _hover("MOT_THST_HOVER", float(hover), config_hover))
    return out


def check_params(dialect: Dialect, values: Mapping[str, float | int | None], *,
                 config_hover: float | None = None, position_available: bool = False,
                 compensate_angle_boost: bool = False) -> list[Finding]:
    if dialect == Dialect.PX4:
        return check_px4_params(values, config_hover=config_hover,
                                position_available=position_available)
    return check_ardupilot_params(values, config_hover=config_hover,
                                  compensate_angle_boost=compensate_angle_boost)


def params_for(dialect: Dialect) -> tuple[str, ...]:
    return PX4_PARAMS if dialect == Dialect.PX4 else ARDUPILOT_PARAMS


# ------------------------------------------------------------------------ camera, blobs


def check_camera(source: str, error: str | None, frames: int, duration_s: float,
                 size: tuple[int, int] | None, expected_size: tuple[int, int],
                 expected_rate_hz: float) -> list[Finding]:
    if error is not None:
        text = error if source in error else f"camera {source}: {error}"
        return [Finding("camera", "fail", text,
                        "check the camera cable / device path / URL in service.camera_source")]
    if frames == 0:
        return [Finding("camera", "fail", f"camera {source} opened but sent no frame",
                        "check that nothing else uses the camera")]
    out = []
    if size is not None and tuple(size) != tuple(expected_size):
        out.append(Finding("camera", "fail",
                           f"camera frames are {size[0]}x{size[1]}, the calibration is for "
                           f"{expected_size[0]}x{expected_size[1]}",
                           "set the camera resolution or use a calibration for this size"))
    rate = (frames - 1) / duration_s if duration_s > 0 and frames > 1 else 0.0
    if frames > 1 and rate < 0.8 * expected_rate_hz:
        out.append(Finding("camera", "warn",
                           f"camera delivers {rate:.1f} frames/s, config says "
                           f"{expected_rate_hz:g}",
                           "set camera.rate_hz to what the camera really does, or fix the "
                           "camera mode"))
    if not out:
        out.append(Finding("camera", "ok", f"camera {source}: {frames} frames, "
                                           f"{rate:.1f} frames/s"
                           + (f", {size[0]}x{size[1]}" if size else "")))
    return out


def check_calibration(error: str | None, description: str) -> list[Finding]:
    if error is not None:
        return [Finding("calibration", "fail", f"camera calibration: {error}",
                        "fix camera.calibration_file or the intrinsics in the config")]
    return [Finding("calibration", "ok", description)]


def check_blobs(best_found: int, n_targets: int, required: int, summary: str,
                on_ground: bool = False) -> list[Finding]:
    """`on_ground`: the autopilot reports the vehicle landed (module docstring)."""
    if best_found >= n_targets:
        return [Finding("blobs", "ok", f"all {n_targets} targets detected")]
    if best_found >= required:
        return [Finding("blobs", "warn", f"{summary} (enough to fly: {required} needed)",
                        "check the lighting and the colour settings")]
    if on_ground:
        return [Finding("blobs", "warn", f"{summary}; {required} needed to fly, and the "
                        "vehicle is on the ground, where the pattern is seldom in view",
                        "the companion refuses to engage until it sees them; check again "
                        "with the pattern in view to test the detection")]
    return [Finding("blobs", "fail", f"{summary}; {required} needed to fly",
                    "put the pattern in view, check the lighting and vision colour ranges")]



COLOUR_FIX = ("run `ibvs calibrate-colours --out FILE` with the pattern in view under this "
              "light and include FILE in the companion config (docs/CAMERA.md)")


def check_colours(margins: Sequence[TargetMargin],
                  not_located: Mapping[str, str]) -> list[Finding]:
    """One line per target: its colour range's margin to its own pixels, the floor and the
    other blobs in view (judged by companion.vision.colour_calibration.assess)."""
    out = []
    for m in margins:
        verdict = assess(m)
        if verdict.severity == "ok":
            out.append(Finding("colours", "ok", describe_margin(m)))
        else:
            out.append(Finding("colours", verdict.severity, "; ".join(verdict.problems),
                               COLOUR_FIX))
    for name, why in not_located.items():
        out.append(Finding("colours", "warn",
                           f"{name}: not located in view{f' ({why})' if why else ''}, its "
                           "colour margin is not measured", "put the whole pattern in view"))
    return out
