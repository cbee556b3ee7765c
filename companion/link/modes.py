"""Flight-mode tables shared by the companion and the SITL stand-in (one truth for both).

Pure data and functions, no I/O. Two dialects:

- ``Dialect.PX4``: ``custom_mode`` is a little-endian uint32 whose byte 2 is the main mode
  and byte 3 the sub mode (docs/WIRE.md §2.2); DO_SET_MODE carries p1 = base_mode with
  CUSTOM (1), p2 = main, p3 = sub.
- ``Dialect.ARDUPILOT`` (Copter): ``custom_mode`` is the Copter mode number
  (docs/WIRE.md §3.1); DO_SET_MODE carries p1 = 1, p2 = mode number.

Every mode has one canonical lower-case *name* per dialect (``"hold"``, ``"offboard"``,
``"guided_nogps"``...) and a *label* as ground stations print it (``"AUTO.LOITER"``,
``"GUIDED_NOGPS"``). User-facing aliases (``"loiter"``, ``"position"``, ``"altctl"``,
``"stabilized"``...) resolve to a canonical name with :func:`resolve`.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.dialect import DIALECT_NAMES, Dialect

DIALECTS: tuple[Dialect, ...] = tuple(Dialect)

# MAV_AUTOPILOT values that identify a dialect in HEARTBEAT.autopilot.
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

# MAV_MODE_FLAG bits (docs/WIRE.md §8.2).
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_TEST = 2
MODE_FLAG_AUTO = 4
MODE_FLAG_GUIDED = 8
MODE_FLAG_STABILIZE = 16
MODE_FLAG_HIL = 32
MODE_FLAG_MANUAL_INPUT = 64
MODE_FLAG_SAFETY_ARMED = 128


class ModeError(ValueError):
    """A mode name, number or dialect that does not exist; the message lists what does."""


@dataclass(frozen=True)
class ModeInfo:
    """One flight mode of one dialect, with everything needed to put it on the wire."""

    dialect: Dialect
    name: str  # canonical lower-case name, e.g. "hold"
    label: str  # what ground stations print, e.g. "AUTO.LOITER"
    custom_mode: int  # HEARTBEAT.custom_mode / SET_MODE.custom_mode
    base_flags: int  # HEARTBEAT.base_mode while disarmed (add SAFETY_ARMED when armed)
    needs_position: bool  # unavailable without a position estimate (--no-position)
    needs_manual_control: bool  # pilot-driven: needs RC/joystick input to fly

    def base_mode(self, armed: bool) -> int:
        """HEARTBEAT.base_mode for this mode (docs/WIRE.md §2.1 / §3.1)."""
        return self.base_flags | (MODE_FLAG_SAFETY_ARMED if armed else 0)

    def set_mode_params(self) -> tuple[float, float, float]:
        """(p1, p2, p3) of MAV_CMD_DO_SET_MODE (176) selecting this mode."""
        if self.dialect == Dialect.PX4:
            main, sub = px4_decode(self.custom_mode)
            return (float(MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))
        return (float(MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.custom_mode), 0.0)


# ----------------------------------------------------------------------------------- PX4

PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7

PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6
PX4_AUTO_FOLLOW_TARGET = 8
PX4_AUTO_PRECLAND = 9
PX4_AUTO_VTOL_TAKEOFF = 10


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """Encode a PX4 (main, sub) mode as HEARTBEAT.custom_mode (byte 2 main, byte 3 sub)."""
    if not (0 <= main_mode <= 255 and 0 <= sub_mode <= 255):
        raise ModeError(f"PX4 main/sub mode out of byte range: main={main_mode} sub={sub_mode}")
    return (main_mode << 16) | (sub_mode << 24)


def px4_decode(custom_mode: int) -> tuple[int, int]:
    """Decode a PX4 custom_mode into (main_mode, sub_mode)."""
    value = int(custom_mode) & 0xFFFFFFFF
    return (value >> 16) & 0xFF, (value >> 24) & 0xFF


_AUTO_FLAGS = (
    MODE_FLAG_CUSTOM_MODE_ENABLED | MODE_FLAG_AUTO | MODE_FLAG_GUIDED | MODE_FLAG_STABILIZE
)
_MANUAL_FLAGS = MODE_FLAG_CUSTOM_MODE_ENABLED | MODE_FLAG_MANUAL_INPUT | MODE_FLAG_STABILIZE

# name: (label, main, sub, base_flags, needs_position, needs_manual_control)
_PX4_TABLE: dict[str, tuple[str, int, int, int, bool, bool]] = {
    "manual": ("MANUAL", PX4_MAIN_MANUAL, 0, _MANUAL_FLAGS, False, True),
    "altctl": ("ALTCTL", PX4_MAIN_ALTCTL, 0, _MANUAL_FLAGS, False, True),
    "position": ("POSCTL", PX4_MAIN_POSCTL, 0, _MANUAL_FLAGS, True, True),
    "position_orbit": ("POSCTL.ORBIT", PX4_MAIN_POSCTL, 1, 17, True, False),
    "position_slow": ("POSCTL.SLOW", PX4_MAIN_POSCTL, 2, _MANUAL_FLAGS, True, True),
    "ready": ("AUTO.READY", PX4_MAIN_AUTO, PX4_AUTO_READY, _AUTO_FLAGS, True, False),
    "takeoff": ("AUTO.TAKEOFF", PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF, _AUTO_FLAGS, True, False),
    "hold": ("AUTO.LOITER", PX4_MAIN_AUTO, PX4_AUTO_LOITER, _AUTO_FLAGS, True, False),
    "mission": ("AUTO.MISSION", PX4_MAIN_AUTO, PX4_AUTO_MISSION, _AUTO_FLAGS, True, False),
    "rtl": ("AUTO.RTL", PX4_MAIN_AUTO, PX4_AUTO_RTL, _AUTO_FLAGS, True, False),
    # LAND without a position estimate becomes PX4's DESCEND, reported as AUTO.LAND.
    "land": ("AUTO.LAND", PX4_MAIN_AUTO, PX4_AUTO_LAND, _AUTO_FLAGS, False, False),
    "follow_target": (
        "AUTO.FOLLOW_TARGET", PX4_MAIN_AUTO, PX4_AUTO_FOLLOW_TARGET, 17, True, False,
    ),
    "precland": ("AUTO.PRECLAND", PX4_MAIN_AUTO, PX4_AUTO_PRECLAND, _AUTO_FLAGS, True, False),
    "vtol_takeoff": (
        "AUTO.VTOL_TAKEOFF", PX4_MAIN_AUTO, PX4_AUTO_VTOL_TAKEOFF, _AUTO_FLAGS, True, False,
    ),
    "acro": (
        "ACRO", PX4_MAIN_ACRO, 0, MODE_FLAG_CUSTOM_MODE_ENABLED | MODE_FLAG_MANUAL_INPUT,
        False, True,
    ),
    # Attitude/position offboard: CUSTOM | STABILIZE (17); body-rate offboard reports 1.
    "offboard": ("OFFBOARD", PX4_MAIN_OFFBOARD, 0, 17, False, False),
    "stabilized": ("STABILIZED", PX4_MAIN_STABILIZED, 0, _MANUAL_FLAGS, False, True),
}

_PX4_ALIASES: dict[str, str] = {
    "loiter": "hold",
    "auto.loiter": "hold",
    "posctl": "position",
    "altitude": "altctl",
    "stabilize": "stabilized",
    "return": "rtl",
    "auto": "mission",
    "auto.mission": "mission",
    "auto.takeoff": "takeoff",
    "auto.land": "land",
    "auto.rtl": "rtl",
    "auto.ready": "ready",
}

# ----------------------------------------------------------------------------- ArduPilot

_AP_NUMBERS: dict[str, int] = {
    "stabilize": 0, "acro": 1, "alt_hold": 2, "auto": 3, "guided": 4, "loiter": 5, "rtl": 6,
    "circle": 7, "land": 9, "drift": 11, "sport": 13, "flip": 14, "autotune": 15,
    "poshold": 16, "brake": 17, "throw": 18, "avoid_adsb": 19, "guided_nogps": 20,
    "smart_rtl": 21, "flowhold": 22, "follow": 23, "zigzag": 24, "systemid": 25,
    "autorotate": 26, "auto_rtl": 27, "turtle": 28,
}
# Modes that set MAV_MODE_FLAG_GUIDED in ArduCopter's base_mode() (docs/WIRE.md §3.1).
_AP_GUIDED_FLAG_MODES = frozenset(
    {"auto", "rtl", "loiter", "avoid_adsb", "follow", "guided", "circle", "poshold", "brake",
     "smart_rtl"}
)
_AP_POSITION_MODES = frozenset(
    {"auto", "guided", "loiter", "rtl", "circle", "drift", "poshold", "brake", "throw",
     "avoid_adsb", "smart_rtl", "follow", "zigzag", "auto_rtl"}
)
_AP_MANUAL_MODES = frozenset(
    {"stabilize", "acro", "alt_hold", "drift", "sport", "flip", "autotune", "poshold",
     "flowhold", "zigzag", "systemid", "turtle"}
)
_AP_ALIASES: dict[str, str] = {
    "hold": "loiter",
    "position": "poshold",
    "altctl": "alt_hold",
    "altitude": "alt_hold",
    "stabilized": "stabilize",
    # Copter has no unstabilised mode; STABILIZE is the most direct pilot mode.
    "manual": "stabilize",
    "mission": "auto",
    "return": "rtl",
    # The attitude-offboard mode of ArduPilot (no position needed) is GUIDED_NOGPS.
    "offboard": "guided_nogps",
}


def _px4_info(name: str) -> ModeInfo:
    label, main, sub, flags, needs_pos, needs_manual = _PX4_TABLE[name]
    return ModeInfo(Dialect.PX4, name, label, px4_custom_mode(main, sub), flags, needs_pos, needs_manual)


def _ap_info(name: str) -> ModeInfo:
    flags = MODE_FLAG_CUSTOM_MODE_ENABLED | MODE_FLAG_STABILIZE | MODE_FLAG_MANUAL_INPUT
    if name in _AP_GUIDED_FLAG_MODES:
        flags |= MODE_FLAG_GUIDED
    return ModeInfo(
        Dialect.ARDUPILOT, name, name.upper(), _AP_NUMBERS[name], flags,
        name in _AP_POSITION_MODES, name in _AP_MANUAL_MODES,
    )


PX4_MODES: dict[str, ModeInfo] = {n: _px4_info(n) for n in _PX4_TABLE}
ARDUPILOT_MODES: dict[str, ModeInfo] = {n: _ap_info(n) for n in _AP_NUMBERS}
_BY_DIALECT: dict[Dialect, dict[str, ModeInfo]] = {Dialect.PX4: PX4_MODES,
                                                   Dialect.ARDUPILOT: ARDUPILOT_MODES}
_ALIASES: dict[Dialect, dict[str, str]] = {Dialect.PX4: _PX4_ALIASES,
                                           Dialect.ARDUPILOT: _AP_ALIASES}

# The mode the companion flies in with SET_ATTITUDE_TARGET, per dialect.
ATTITUDE_CONTROL_MODE: dict[Dialect, str] = {Dialect.PX4: "offboard",
                                             Dialect.ARDUPILOT: "guided_nogps"}

# What a failsafe asks for, per `[service] failsafe_action` and dialect (docs/SAFETY.md 13):
# modes that hold or land whatever the sticks are doing. ArduPilot's LOITER reads the
# throttle stick as a climb-rate demand (at minimum it descends at full rate into the
# ground); BRAKE reads no stick at all, stops and holds position and altitude. PX4's
# AUTO.LOITER holds whatever the sticks' positions; moving them (MAN_OVERRIDE_SPD) hands the
# vehicle to the pilot in POSCTL. LAND reads no throttle on either.
FAILSAFE_MODES: dict[tuple[str, Dialect], str] = {
    ("hold", Dialect.PX4): "hold",
    ("hold", Dialect.ARDUPILOT): "brake",
    ("land", Dialect.PX4): "land",
    ("land", Dialect.ARDUPILOT): "land",
}


def failsafe_mode(dialect: Dialect, action: str) -> str:
    """The canonical mode name a failsafe `action` ("hold" or "land") asks `dialect` for."""
    try:
        return FAILSAFE_MODES[(action, check_dialect(dialect))]
    except KeyError:
        raise ModeError(f"unknown failsafe action {action!r}; expected 'hold' or 'land'") from None


def check_dialect(dialect: str) -> Dialect:
    """The `Dialect` named by `dialect`, else raise ModeError naming the valid ones."""
    try:
        return Dialect(dialect)
    except ValueError:
        raise ModeError(f"unknown autopilot dialect {dialect!r}; "
                        f"expected one of {DIALECT_NAMES}") from None


def dialect_from_autopilot(autopilot: int) -> Dialect:
    """Dialect from HEARTBEAT.autopilot (12 PX4, 3 ArduPilot)."""
    if autopilot == MAV_AUTOPILOT_PX4:
        return Dialect.PX4
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Dialect.ARDUPILOT
    raise ModeError(f"HEARTBEAT.autopilot {autopilot} is neither PX4 (12) nor ArduPilot (3)")


def mode_names(dialect: str) -> list[str]:
    """Canonical mode names of a dialect, in table order."""
    return list(_BY_DIALECT[check_dialect(dialect)])


def resolve(dialect: str, name: str) -> ModeInfo:
    """Look up a mode by canonical name, alias or label (case-insensitive)."""
    dialect = check_dialect(dialect)
    table = _BY_DIALECT[dialect]
    key = name.strip().lower()
    key = _ALIASES[dialect].get(key, key)
    if key in table:
        return table[key]
    for info in table.values():
        if info.label.lower() == key:
            return info
    aliases = sorted(_ALIASES[dialect])
    raise ModeError(
        f"unknown {dialect} flight mode {name!r}; known modes: {', '.join(table)}; "
        f"aliases: {', '.join(aliases)}"
    )


def to_wire(dialect: str, name: str, armed: bool = False) -> tuple[int, int]:
    """(base_mode, custom_mode) of a mode as a HEARTBEAT would carry it."""
    info = resolve(dialect, name)
    return info.base_mode(armed), info.custom_mode


def from_custom_mode(dialect: str, custom_mode: int) -> ModeInfo | None:
    """Mode for a HEARTBEAT/SET_MODE custom_mode, or None if the dialect has no such mode.

    PX4 quirk kept here: AUTO with sub mode 0 is read as MISSION (docs/WIRE.md §2.6 rule 4).
    """
    dialect = check_dialect(dialect)
    custom_mode = int(custom_mode) & 0xFFFFFFFF
    if dialect == Dialect.PX4:
        main, sub = px4_decode(custom_mode)
        if main == PX4_MAIN_AUTO and sub == 0:
            sub = PX4_AUTO_MISSION
        if main != PX4_MAIN_AUTO and main != PX4_MAIN_POSCTL:
            sub = 0  # sub bytes are meaningless outside AUTO/POSCTL
        custom_mode = px4_custom_mode(main, sub)
    for info in _BY_DIALECT[dialect].values():
        if info.custom_mode == custom_mode:
            return info
    return None


def from_heartbeat(autopilot: int, custom_mode: int) -> ModeInfo | None:
    """Mode from HEARTBEAT.autopilot and .custom_mode (None for unknown autopilots/modes)."""
    try:
        dialect = dialect_from_autopilot(autopilot)
    except ModeError:
        return None
    return from_custom_mode(dialect, custom_mode)


def from_set_mode_command(dialect: str, p1: float, p2: float, p3: float) -> ModeInfo | None:
    """Mode requested by DO_SET_MODE (p1 base_mode, p2 custom main/number, p3 sub).

    Returns None if the mode is unknown. Without the CUSTOM flag, PX4's legacy mapping of the
    base_mode flags applies (AUTO -> mission, GUIDED -> position, STABILIZE -> stabilized,
    else manual); ArduPilot needs the CUSTOM flag (callers answer UNSUPPORTED).
    """
    dialect = check_dialect(dialect)
    base = int(p1) if p1 == p1 else 0  # NaN-safe
    if not base & MODE_FLAG_CUSTOM_MODE_ENABLED:
        if dialect == Dialect.ARDUPILOT:
            return None
        if base & MODE_FLAG_AUTO:
            return PX4_MODES["mission"]
        if base & MODE_FLAG_GUIDED:
            return PX4_MODES["position"]
        if base & MODE_FLAG_STABILIZE:
            return PX4_MODES["stabilized"]
        return PX4_MODES["manual"]
    if p2 != p2 or not 0 <= p2 <= 255:
        return None
    if dialect == Dialect.PX4:
        sub = int(p3) if p3 == p3 and 0 <= p3 <= 255 else 0
        return from_custom_mode(Dialect.PX4, px4_custom_mode(int(p2), sub))
    return from_custom_mode(Dialect.ARDUPILOT, int(p2))
