"""Failsafe causes, actions and the parameter tables that choose an action (pure).

A cause is what `Autopilot.failsafe` reports (the truth log's `failsafe` column); an action
is the mode (or drastic step) the failsafe takes. PX4: COM_OBL_RC_ACT (offboard loss) and
NAV_DLL_ACT (data link loss, MAVLINK.md 2.7); ArduPilot: FS_GCS_ENABLE (MAVLINK.md 3.4).
"""

from __future__ import annotations

# causes
OFFBOARD = "offboard"
GCS = "gcs"

# actions
HOLD, RTL, LAND, TERMINATE, DISARM = "hold", "rtl", "land", "terminate", "disarm"
# mode actions as PX4's STATUSTEXT names them
ACTION_LABELS = {HOLD: "Hold", RTL: "Return", LAND: "Land"}

_PX4_OFFBOARD_LOSS = {0: HOLD, 1: HOLD, 2: HOLD, 3: RTL, 4: LAND, 5: HOLD, 6: TERMINATE,
                      7: DISARM}
_PX4_DATA_LINK_LOSS = {1: HOLD, 2: RTL, 3: LAND, 5: TERMINATE}
_AP_GCS_LOSS = {1: RTL, 2: RTL, 3: RTL, 4: LAND, 5: LAND, 6: RTL, 7: LAND}
AP_GCS_TIMEOUT_S = 5.0


def without_position(action: str, position_available: bool) -> str:
    """Hold and Return need a position estimate; without one the vehicle lands."""
    if action in (HOLD, RTL) and not position_available:
        return LAND
    return action


def offboard_loss_action(com_obl_rc_act: float) -> str:
    """PX4 COM_OBL_RC_ACT -> action (unknown values hold)."""
    return _PX4_OFFBOARD_LOSS.get(int(com_obl_rc_act), HOLD)


def data_link_loss_action(px4: bool, act: float) -> str | None:
    """PX4 NAV_DLL_ACT or ArduPilot FS_GCS_ENABLE -> action (None: only warn)."""
    table = _PX4_DATA_LINK_LOSS if px4 else _AP_GCS_LOSS
    return table.get(int(act))
