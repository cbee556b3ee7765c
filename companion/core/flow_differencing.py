"""Which two frames the visual velocity W is differenced from, and in which form (pure).

W comes from the features of consecutive frames (`companion.core.flow`). The previous frame
counts only if it is less than MAX_FRAME_GAP_S older; otherwise (the first frame since
engaging, or after a gap) there is no estimate and the servo assumes rest, as the paper's
start does. Times are exposure times on the autopilot clock (s); q, Q are the body-frame
features of eq. 9 and 11, R the attitude body->NED at the exposure, Omega the body rates.

Forms: "inertial" (the default: each frame's q, Q rotated with its own attitude, no gyro;
docs/DECISIONS.md), "body" (the paper's body-frame form with the gyro, midpoint Q) and
"literal" (the body form with the newest frame's Q).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from companion.core.errors import CoreError
from companion.core.flow import FlowEstimate, flow_body, flow_inertial

FLOW_FORMS = ("inertial", "body", "literal")
MAX_FRAME_GAP_S = 0.5  # a longer gap between frames restarts the W differencing


class FlowSample(Protocol):
    """What differencing needs of one frame."""

    @property
    def t_s(self) -> float: ...
    @property
    def q(self) -> np.ndarray: ...
    @property
    def Q(self) -> np.ndarray: ...
    @property
    def R(self) -> np.ndarray: ...
    @property
    def omega(self) -> np.ndarray: ...


def check_flow_form(form: str) -> None:
    if form not in FLOW_FORMS:
        raise CoreError(f"flow form must be one of {FLOW_FORMS}, got {form!r}")


def flow_between(form: str, prev: FlowSample | None, curr: FlowSample) -> FlowEstimate | None:
    """W from the previous frame to this one, or None when there is no usable previous frame.

    Raises a CoreError (never returns NaN) when the features give no finite W.
    """
    if prev is None or not 0.0 < curr.t_s - prev.t_s <= MAX_FRAME_GAP_S:
        return None
    dt = curr.t_s - prev.t_s
    if form == "inertial":
        return flow_inertial(prev.q, prev.R, prev.Q, curr.q, curr.R, curr.Q, dt, t_curr=curr.t_s)
    return flow_body(prev.q, prev.Q, curr.q, curr.Q, curr.omega, dt,
                     literal=form == "literal", R_ned_body=curr.R, t_curr=curr.t_s)
