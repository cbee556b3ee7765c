"""The autopilot parameters a SITL flight sets (deploy/README.md §2, with the names of the
current releases: ArduCopter 4.7, PX4 main; docs/SITL.md §4)."""

from __future__ import annotations

from companion.dialect import Dialect

ARDUPILOT_PARAMS: dict[str, float] = {
    "GUID_OPTIONS": 8,  # required: the setpoint's thrust is a thrust, not a climb rate
    "GUID_TIMEOUT": 1,  # GUIDED_NOGPS levels and holds after 1 s without a setpoint
    "ATC_ANGLE_BOOST": 0,  # the companion's thrust already carries the tilt
    # the hover thrust MOT_HOVER_LEARN reaches on the SITL quad (docs/SITL.md §5.3), as a
    # vehicle holds it after its first flights
    "MOT_THST_HOVER": 0.37,
}

PX4_PARAMS: dict[str, float] = {
    "COM_OBL_RC_ACT": 4,  # Land when the companion's setpoints stop
    "COM_OF_LOSS_T": 1.0,  # ... after 1 s
    "MPC_THR_HOVER": 0.49,  # the SIH quad-X's hover thrust (1 kg, 5 N per rotor)
}


def sitl_hover_param(dialect: Dialect) -> dict[str, float]:
    """The hover-thrust parameter a SITL flight of `dialect` sets, by name."""
    if dialect == Dialect.ARDUPILOT:
        return {"MOT_THST_HOVER": ARDUPILOT_PARAMS["MOT_THST_HOVER"]}
    return {"MPC_THR_HOVER": PX4_PARAMS["MPC_THR_HOVER"]}


def parm_file_text(params: dict[str, float]) -> str:
    """ArduPilot's defaults-file format: a name and a value per line."""
    return "".join(f"{name} {value:g}\n" for name, value in params.items())
