"""The servo's numerical faults: what went wrong (a kind) and the words that say it.

A fault never reaches the wire as a NaN: the servo task reports it, the state machine turns
it into a failsafe whose reason is `text`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class FaultKind(str, Enum):
    """Which computation failed."""

    Q_SINGULAR = "q_singular"  # the interaction matrix Q is (near) singular
    NON_FINITE_RAYS = "non_finite_rays"
    NON_FINITE_LAW = "non_finite_law"
    NON_FINITE_ADAPTATION = "non_finite_adaptation"
    NON_FINITE_SETPOINT = "non_finite_setpoint"
    TASK_CRASHED = "task_crashed"  # the step that computes setpoints crashed (and restarted)

    __str__ = str.__str__


@dataclass(frozen=True)
class ServoFault:
    """One numerical fault: its kind and its description, e.g. "Q near singular (...)"."""

    kind: FaultKind
    text: str
