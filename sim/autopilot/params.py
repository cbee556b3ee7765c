"""The stand-in's parameter table and the MAVLink parameter protocol rules (pure).

PX4 (docs/WIRE.md §2.9): only INT32 and REAL32; INT32 travels *bytewise* (the int32 bit pattern
in the float field). A PARAM_SET whose type differs from the stored type is not applied and
gets no reply; unknown names get no reply.

ArduPilot (docs/WIRE.md §3.5): native INT8/INT16/INT32/REAL32 with *C-cast* encoding (the
number itself in the float). The stored type never changes; a PARAM_SET is converted to it.

Both: values outside a parameter's documented range, NaN or infinity are refused (no echo)
and reported with a STATUSTEXT; this is stricter than the real autopilots (which leave range
checks to the ground station) so that garbage on the wire can never set an unsafe value.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from companion.dialect import Dialect
from companion.link.modes import check_dialect

# MAV_PARAM_TYPE
INT8 = 2
INT16 = 4
INT32 = 6
REAL32 = 9
_INT_TYPES = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-(2**31), 2**31 - 1)}


@dataclass(frozen=True)
class ParamDef:
    name: str
    type: int
    default: float
    min: float = -math.inf
    max: float = math.inf
    description: str = ""


def px4_params(hover_thrust: float, sysid: int) -> list[ParamDef]:
    """PX4-flavoured parameters (docs/WIRE.md §2.9); MPC_THR_HOVER reports the nominal hover."""
    return [
        ParamDef("MAV_SYS_ID", INT32, sysid, 1, 250, "system id (needs a restart)"),
        ParamDef("MAV_TYPE", INT32, 2, 0, 50, "HEARTBEAT.type"),
        ParamDef("MAV_PROTO_VER", INT32, 2, 0, 2, "0 v1 until v2 heard, 1 v1 only, 2 v2"),
        ParamDef("MAV_SIGN_CFG", INT32, 0, 0, 2, "signing: 0 accept unsigned, 1/2 require"),
        ParamDef("SYS_AUTOSTART", INT32, 4001, 0, 10**7, "airframe id (x500)"),
        ParamDef("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, "offboard loss timeout, s"),
        ParamDef("COM_OBL_RC_ACT", INT32, 0, 0, 7, "offboard loss action"),
        ParamDef("COM_FAIL_ACT_T", REAL32, 5.0, 0.0, 25.0, "failsafe delay (hold), s"),
        ParamDef("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0, "auto-disarm after landing, s"),
        ParamDef("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 60.0, "auto-disarm before takeoff, s"),
        ParamDef("COM_RC_IN_MODE", INT32, 4, 0, 4, "4 = no manual control needed"),
        ParamDef("COM_ARM_WO_GPS", INT32, 1, 0, 2, "allow arming without GPS"),
        ParamDef("COM_DL_LOSS_T", INT32, 10, 5, 300, "GCS link loss timeout, s"),
        ParamDef("NAV_DLL_ACT", INT32, 0, 0, 6, "GCS link loss action (0 disabled)"),
        ParamDef("COM_OBC_LOSS_T", REAL32, 5.0, 0.0, 60.0, "onboard computer loss timeout, s"),
        ParamDef("COM_TAKEOFF_ACT", INT32, 0, 0, 1, "after takeoff: 0 hold"),
        ParamDef("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 80.0, "takeoff altitude, m"),
        ParamDef("MPC_THR_HOVER", REAL32, hover_thrust, 0.1, 0.8, "nominal hover thrust"),
        ParamDef("MPC_THR_MIN", REAL32, 0.12, 0.05, 1.0, "minimum collective thrust"),
        ParamDef("MPC_THR_MAX", REAL32, 1.0, 0.0, 1.0, "maximum collective thrust"),
        ParamDef("MPC_TKO_SPEED", REAL32, 1.5, 1.0, 5.0, "takeoff climb rate, m/s"),
        ParamDef("MPC_LAND_SPEED", REAL32, 0.7, 0.3, 3.0, "landing descent rate, m/s"),
        ParamDef("MPC_TILTMAX_AIR", REAL32, 45.0, 20.0, 89.0, "tilt limit, deg"),
        ParamDef("RTL_RETURN_ALT", REAL32, 60.0, 0.0, 150.0, "return altitude, m"),
        ParamDef("THR_MDL_FAC", REAL32, 0.0, 0.0, 1.0, "thrust curve factor"),
    ]


def ardupilot_params(hover_thrust: float, sysid: int) -> list[ParamDef]:
    """ArduPilot Copter parameters (docs/WIRE.md §3.5); MOT_THST_HOVER = nominal hover."""
    return [
        ParamDef("SYSID_THISMAV", INT16, sysid, 1, 255, "system id"),
        ParamDef("FRAME_CLASS", INT8, 1, 0, 15, "1 quad"),
        ParamDef("FRAME_TYPE", INT8, 1, 0, 18, "1 X"),
        ParamDef("GUID_OPTIONS", INT32, 0, 0, 255, "bit 3: SET_ATTITUDE_TARGET gives thrust"),
        ParamDef("GUID_TIMEOUT", REAL32, 3.0, 0.1, 5.0, "guided attitude target timeout, s"),
        ParamDef("WPNAV_SPEED_UP", REAL32, 250.0, 10.0, 1000.0, "max climb rate, cm/s"),
        ParamDef("WPNAV_SPEED_DN", REAL32, 150.0, 10.0, 500.0, "max descent rate, cm/s"),
        ParamDef("MOT_THST_HOVER", REAL32, hover_thrust, 0.125, 0.6875, "hover throttle"),
        ParamDef("MOT_HOVER_LEARN", INT8, 2, 0, 2, "hover learning (not simulated)"),
        ParamDef("ATC_ANGLE_BOOST", INT8, 1, 0, 1, "divide throttle by cos(tilt)"),
        ParamDef("ANGLE_MAX", INT16, 3000, 1000, 8000, "tilt limit, cdeg"),
        ParamDef("DISARM_DELAY", INT8, 10, 0, 127, "auto-disarm on the ground, s"),
        ParamDef("ARMING_CHECK", INT32, 1, 0, 2**20, "pre-arm checks (bitmask)"),
        ParamDef("LAND_SPEED", INT16, 50, 30, 200, "final landing speed, cm/s"),
        ParamDef("PILOT_TKOFF_ALT", REAL32, 0.0, 0.0, 1000.0, "takeoff altitude, cm"),
        ParamDef("PILOT_SPEED_UP", INT16, 250, 50, 500, "pilot's max climb rate, cm/s"),
        ParamDef("PILOT_SPEED_DN", INT16, 0, 0, 500,
                 "pilot's max descent rate, cm/s (0: PILOT_SPEED_UP)"),
        ParamDef("PILOT_ACCEL_Z", INT16, 250, 50, 500, "pilot's vertical acceleration, cm/s/s"),
        ParamDef("THR_DZ", INT16, 100, 0, 300, "throttle deadzone around mid-stick, PWM"),
        ParamDef("RTL_ALT", INT32, 1500, 200, 300000, "RTL altitude, cm"),
        ParamDef("FS_GCS_ENABLE", INT8, 0, 0, 7, "GCS failsafe"),
    ]


def encode_wire(dialect: Dialect, ptype: int, value: float) -> float:
    """The float that goes into PARAM_VALUE.param_value."""
    if dialect == Dialect.PX4 and ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_wire(dialect: Dialect, ptype: int, wire_value: float) -> float:
    """The parameter value a PARAM_SET carries (raises ValueError if not representable)."""
    if dialect == Dialect.PX4 and ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
    return float(wire_value)


class ParamStore:
    """Named parameters with stable order, types and ranges, for one dialect."""

    def __init__(self, dialect: str, defs: list[ParamDef], overrides: dict[str, float] | None = None):
        self.dialect: Dialect = check_dialect(dialect)
        self._defs = {d.name: d for d in defs}
        self._order = [d.name for d in defs]
        self._values = {d.name: float(d.default) for d in defs}
        for name, value in (overrides or {}).items():
            if name not in self._defs:
                raise ValueError(f"unknown {dialect} parameter {name!r} in [autopilot.params]")
            err = self._check(self._defs[name], float(value))
            if err:
                raise ValueError(f"[autopilot.params] {name}: {err}")
            self._values[name] = self._coerce(self._defs[name], float(value))
        self.listeners: list = []  # callables(name, value) run after a successful set

    @classmethod
    def for_dialect(cls, dialect: str, hover_thrust: float, sysid: int,
                    overrides: dict[str, float] | None = None) -> ParamStore:
        defs = px4_params if check_dialect(dialect) == Dialect.PX4 else ardupilot_params
        return cls(dialect, defs(hover_thrust, sysid), overrides)

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: str) -> bool:
        return name in self._defs

    def names(self) -> list[str]:
        return list(self._order)

    def definition(self, name: str) -> ParamDef:
        return self._defs[name]

    def get(self, name: str) -> float:
        return self._values[name]

    def index(self, name: str) -> int:
        return self._order.index(name)

    def name_at(self, index: int) -> str | None:
        return self._order[index] if 0 <= index < len(self._order) else None

    @staticmethod
    def _coerce(d: ParamDef, value: float) -> float:
        return float(round(value)) if d.type in _INT_TYPES else float(struct.unpack(
            "<f", struct.pack("<f", value))[0])

    @staticmethod
    def _check(d: ParamDef, value: float) -> str | None:
        if not math.isfinite(value):
            return f"value {value} is not finite"
        lo, hi = _INT_TYPES.get(d.type, (-math.inf, math.inf))
        if not (max(lo, d.min) <= value <= min(hi, d.max)):
            return f"value {value:g} outside [{d.min:g}, {d.max:g}]"
        return None

    def set_local(self, name: str, value: float) -> str | None:
        """Set from inside the stand-in; returns an error text instead of raising."""
        d = self._defs.get(name)
        if d is None:
            return f"unknown parameter {name}"
        err = self._check(d, value)
        if err:
            return f"{name}: {err}"
        self._values[name] = self._coerce(d, value)
        for listener in self.listeners:
            listener(name, self._values[name])
        return None

    def handle_set(self, name: str, wire_value: float, wire_type: int) -> tuple[bool, str | None]:
        """Apply a PARAM_SET. Returns (echo, warning): echo is True when a PARAM_VALUE must
        be sent; warning is a STATUSTEXT for a refused value (None: silent refusal)."""
        d = self._defs.get(name)
        if d is None:
            return False, None  # unknown name: no reply (both autopilots)
        if self.dialect == Dialect.PX4 and wire_type != d.type:
            return False, None  # PX4: type mismatch is not applied, no reply
        value = decode_wire(self.dialect, d.type, wire_value)
        err = self.set_local(name, value)
        if err:
            return False, f"[pm] {err}"
        return True, None

    def wire(self, name: str) -> tuple[str, float, int, int, int]:
        """(param_id, param_value, param_type, param_count, param_index) for PARAM_VALUE."""
        d = self._defs[name]
        return (name, encode_wire(self.dialect, d.type, self._values[name]), d.type,
                len(self._order), self._order.index(name))
