"""Failsafe causes, actions and the parameter tables that choose an action (pure).

A cause is what `Autopilot.failsafe` reports (the truth log's `failsafe` column is 1 while
one is active); an action is the mode (or drastic step) the failsafe takes. PX4:
COM_OBL_RC_ACT (offboard loss, docs/WIRE.md §2.7) and NAV_DLL_ACT (data link loss, §1.4);
ArduPilot: FS_GCS_ENABLE (§3.5).
"""

from __future__ import annotations

from enum import Enum


class FailsafeCause(str, Enum):
    """Which autopilot failsafe is active."""

    OFFBOARD = "offboard"  # the offboard setpoint stream stopped (PX4 COM_OF_LOSS_T)
    GCS = "gcs"  # the ground station's link was lost (COM_DL_LOSS_T / FS_GCS)

    __str__ = str.__str__


class FailsafeAction(str, Enum):
    """What a failsafe does: a mode (canonical name) or a drastic step."""

    HOLD = "hold"
    RTL = "rtl"
    LAND = "land"
    TERMINATE = "terminate"
    DISARM = "disarm"

    __str__ = str.__str__


# mode actions as PX4's STATUSTEXT names them
ACTION_LABELS = {FailsafeAction.HOLD: "Hold", FailsafeAction.RTL: "Return",
                 FailsafeAction.LAND: "Land"}

_HOLD, _RTL, _LAND = FailsafeAction.HOLD, FailsafeAction.RTL, FailsafeAction.LAND
_PX4_OFFBOARD_LOSS = {0: _HOLD, 1: _HOLD, 2: _HOLD, 3: _RTL, 4: _LAND, 5: _HOLD,
                      6: FailsafeAction.TERMINATE, 7: FailsafeAction.DISARM}
_PX4_DATA_LINK_LOSS = {1: _HOLD, 2: _RTL, 3: _LAND, 5: FailsafeAction.TERMINATE}
_AP_GCS_LOSS = {1: _RTL, 2: _RTL, 3: _RTL, 4: _LAND, 5: _LAND, 6: _RTL, 7: _LAND}
AP_GCS_TIMEOUT_S = 5.0


def without_position(action: FailsafeAction, position_available: bool) -> FailsafeAction:
    """Hold and Return need a position estimate; without one the vehicle lands."""
    if action in (_HOLD, _RTL) and not position_available:
        return _LAND
    return action


def offboard_loss_action(com_obl_rc_act: float) -> FailsafeAction:
    """PX4 COM_OBL_RC_ACT -> action (unknown values hold)."""
    return _PX4_OFFBOARD_LOSS.get(int(com_obl_rc_act), _HOLD)


def data_link_loss_action(px4: bool, act: float) -> FailsafeAction | None:
    """PX4 NAV_DLL_ACT or ArduPilot FS_GCS_ENABLE -> action (None: only warn)."""
    table = _PX4_DATA_LINK_LOSS if px4 else _AP_GCS_LOSS
    return table.get(int(act))
