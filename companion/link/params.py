"""Parameter value encoding on the wire, per dialect (pure functions, no I/O).

PARAM_VALUE / PARAM_SET carry every value in one float field:

- PX4 stores only INT32 (6) and REAL32 (9); an INT32 travels *bytewise*: its bit pattern is put
  into the float field (so 4 arrives as 5.6e-45). docs/WIRE.md §2.9.
- ArduPilot uses the C cast: the number itself in the float, whatever its native type.
  docs/WIRE.md §3.5.

`decode_value` turns a received (float, type) into the number the autopilot means;
`encode_value` turns a number into the float to put into PARAM_SET.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from companion.dialect import Dialect

# MAV_PARAM_TYPE (docs/WIRE.md §8.2)
PARAM_UINT8 = 1
PARAM_INT8 = 2
PARAM_UINT16 = 3
PARAM_INT16 = 4
PARAM_UINT32 = 5
PARAM_INT32 = 6
PARAM_REAL32 = 9

INTEGER_TYPES = frozenset({PARAM_UINT8, PARAM_INT8, PARAM_UINT16, PARAM_INT16, PARAM_UINT32,
                           PARAM_INT32})
_INT_RANGES = {
    PARAM_UINT8: (0, 2**8 - 1),
    PARAM_INT8: (-(2**7), 2**7 - 1),
    PARAM_UINT16: (0, 2**16 - 1),
    PARAM_INT16: (-(2**15), 2**15 - 1),
    PARAM_UINT32: (0, 2**32 - 1),
    PARAM_INT32: (-(2**31), 2**31 - 1),
}
_STRUCT = {
    PARAM_UINT8: "<B", PARAM_INT8: "<b", PARAM_UINT16: "<H", PARAM_INT16: "<h",
    PARAM_UINT32: "<I", PARAM_INT32: "<i",
}
TYPE_NAMES = {
    PARAM_UINT8: "UINT8", PARAM_INT8: "INT8", PARAM_UINT16: "UINT16", PARAM_INT16: "INT16",
    PARAM_UINT32: "UINT32", PARAM_INT32: "INT32", PARAM_REAL32: "REAL32",
}


class ParamEncodingError(ValueError):
    """A value that cannot be represented in the parameter's type."""


@dataclass(frozen=True)
class ParamValue:
    """A decoded parameter: `value` is an int for integer types, a float for REAL32."""

    name: str
    value: float | int
    param_type: int
    index: int = -1
    count: int = 0

    @property
    def type_name(self) -> str:
        return TYPE_NAMES.get(self.param_type, f"type {self.param_type}")


def is_bytewise(dialect: Dialect) -> bool:
    """True when integers travel as their bit pattern (PX4), False for the C cast (ArduPilot)."""
    return dialect == Dialect.PX4


def decode_value(dialect: str, raw: float, param_type: int) -> float | int:
    """The number the autopilot means by PARAM_VALUE.param_value `raw` of `param_type`."""
    if param_type not in INTEGER_TYPES:
        return float(raw)
    if is_bytewise(dialect):
        bits = struct.pack("<f", raw)
        fmt = _STRUCT[param_type]
        size = struct.calcsize(fmt)
        return int(struct.unpack(fmt, bits[:size])[0])
    if not math.isfinite(raw):
        raise ParamEncodingError(f"integer parameter arrived as {raw}")
    return int(round(raw))


def encode_value(dialect: str, value: float, param_type: int) -> float:
    """The float to send in PARAM_SET.param_value for `value` of `param_type`."""
    if not math.isfinite(float(value)):
        raise ParamEncodingError(f"parameter value must be finite, got {value}")
    if param_type not in INTEGER_TYPES:
        return float(value)
    if float(value) != int(value):
        raise ParamEncodingError(
            f"{TYPE_NAMES[param_type]} parameter needs a whole number, got {value}")
    ivalue = int(value)
    lo, hi = _INT_RANGES[param_type]
    if not lo <= ivalue <= hi:
        raise ParamEncodingError(
            f"{ivalue} does not fit a {TYPE_NAMES[param_type]} parameter ({lo}..{hi})")
    if is_bytewise(dialect):
        packed = struct.pack(_STRUCT[param_type], ivalue).ljust(4, b"\x00")
        return struct.unpack("<f", packed)[0]
    return float(ivalue)


def values_equal(a: float | int, b: float | int, param_type: int) -> bool:
    """Equality as a PARAM_SET echo check: exact for integers, float32 precision for REAL32."""
    if param_type in INTEGER_TYPES:
        return int(a) == int(b)
    fa = struct.unpack("<f", struct.pack("<f", float(a)))[0]
    fb = struct.unpack("<f", struct.pack("<f", float(b)))[0]
    return fa == fb or math.isclose(fa, fb, rel_tol=1e-6, abs_tol=1e-9)
