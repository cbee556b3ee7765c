"""The companion service's view of the autopilot: a typed port and the samples it delivers.

`AutopilotPort` is what `companion.service` depends on. `MavlinkLink` implements it over
MAVLink (converting pymavlink messages to the frozen samples below), and the tests' in-process
fake (`tests/companion/fake_autopilot.py`) implements it without a socket. The service never
sees a pymavlink message: every field it reads arrives here, typed, on the autopilot's clock.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from companion.dialect import Dialect
from companion.link import modes
from companion.link.clock import AutopilotClock
from companion.link.params import ParamValue
from companion.link.protocol import (
    AUTOPILOT_VERSION_CAP_SET_ATTITUDE_TARGET,
    SYSTEM_STATUS_NAMES,
)
from companion.link.results import CommandResult, StreamCheck

Unsubscribe = Callable[[], None]


@dataclass(frozen=True)
class AutopilotIdentity:
    system_id: int
    component_id: int
    dialect: Dialect
    mav_type: int
    autopilot: int


@dataclass(frozen=True)
class HeartbeatState:
    """What the autopilot's latest HEARTBEAT says."""

    custom_mode: int
    base_mode: int
    system_status: int
    mode: modes.ModeInfo | None
    received_s: float  # local monotonic arrival time

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & modes.MODE_FLAG_SAFETY_ARMED)

    @property
    def mode_name(self) -> str:
        return self.mode.name if self.mode is not None else f"unknown({self.custom_mode})"

    @property
    def mode_label(self) -> str:
        return self.mode.label if self.mode is not None else f"custom_mode {self.custom_mode}"

    @property
    def system_status_name(self) -> str:
        return SYSTEM_STATUS_NAMES.get(self.system_status, str(self.system_status))


@dataclass(frozen=True)
class ModeAccepted:
    """The last DO_SET_MODE the autopilot ACCEPTED from us: the mode it flies now, known up
    to a second before a HEARTBEAT shows it."""

    mode: str
    at_s: float  # local monotonic time the ACK was handled


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """ATTITUDE_QUATERNION, or ATTITUDE with its Euler angles turned into a quaternion."""

    time_s: float  # autopilot boot time
    q_wxyz: tuple[float, float, float, float]  # body -> NED
    body_rates: tuple[float, float, float]  # p, q, r (rad/s, FRD)


@dataclass(frozen=True, slots=True)
class ImuSample:
    """HIGHRES_IMU's accelerometer: the specific force in the body frame."""

    time_s: float  # autopilot boot time
    specific_force: tuple[float, float, float]  # x, y, z (m/s^2, FRD)
    accel_gyro_valid: bool  # every accelerometer and gyro field of this sample updated


@dataclass(frozen=True, slots=True)
class PositionStamp:
    """A LOCAL_POSITION_NED arrived: its time (position valid), its height and vertical
    speed (the runtime envelope's height above the engagement point and climb rate,
    docs/SAFETY.md 12)."""

    time_s: float  # autopilot boot time
    z_m: float | None = None  # NED down from the local origin; None: not a finite number
    vz_m_s: float | None = None  # NED down; None: not a finite number
    # The whole sample (m, m/s, NED) for the companion's hold (companion/core/hold.py);
    # None when any of it is not a finite number.
    position_ned: tuple[float, float, float] | None = None
    velocity_ned: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class NamedInt:
    """NAMED_VALUE_INT (the lockstep's control messages among them, docs/LOCKSTEP.md)."""

    time_boot_ms: int
    name: str
    value: int
    from_autopilot: bool  # sent by the identified autopilot (else another system/component)


@dataclass(frozen=True, slots=True)
class Statustext:
    severity: int
    text: str


@dataclass(frozen=True)
class AutopilotVersion:
    """What the companion reads of AUTOPILOT_VERSION."""

    flight_sw_version: int  # major, minor, patch, release type: one byte each
    flight_custom_version: bytes  # the first 8 bytes of the firmware's git hash
    board_version: int
    capabilities: int  # MAV_PROTOCOL_CAPABILITY bits

    @property
    def supports_set_attitude_target(self) -> bool:
        return bool(self.capabilities & AUTOPILOT_VERSION_CAP_SET_ATTITUDE_TARGET)


@runtime_checkable
class AutopilotPort(Protocol):
    """One autopilot, as the companion service uses it (from one event loop)."""

    # ---------------------------------------------------------------- state
    @property
    def identity(self) -> AutopilotIdentity | None: ...

    @property
    def heartbeat(self) -> HeartbeatState | None: ...

    @property
    def mode_accepted(self) -> ModeAccepted | None: ...

    @property
    def is_open(self) -> bool: ...

    @property
    def closed_reason(self) -> str | None: ...

    @property
    def autopilot_clock(self) -> AutopilotClock: ...

    def time_boot_ms(self) -> int: ...

    def landed_state(self) -> int | None: ...

    def snapshot(self) -> dict[str, Any]: ...

    # ---------------------------------------------------------------- lifecycle
    async def open(self) -> None: ...

    async def close(self) -> None: ...

    def ignore_restarts(self) -> None:
        """Never take a pause or a time jump for an autopilot restart (a lockstep
        simulation: it pauses at will and its time is the tick's)."""

    def read_when_asked(self, max_wait_s: float) -> None:
        """Read the inputs only in `read_pending`, or when nobody asked for `max_wait_s`:
        no event-loop wake-up per message (a link that cannot is unchanged)."""

    def read_pending(self) -> None:
        """Take in every input that has arrived, now (callbacks run before it returns)."""

    # ---------------------------------------------------------------- inputs
    def on_heartbeat(self, callback: Callable[[HeartbeatState], None]) -> Unsubscribe: ...

    def on_attitude(self, callback: Callable[[AttitudeSample], None]) -> Unsubscribe: ...

    def on_imu(self, callback: Callable[[ImuSample], None]) -> Unsubscribe: ...

    def on_local_position(self, callback: Callable[[PositionStamp], None]) -> Unsubscribe: ...

    def on_named_int(self, callback: Callable[[NamedInt], None]) -> Unsubscribe:
        """NAMED_VALUE_INTs from the autopilot and from any other system or component
        (`NamedInt.from_autopilot` says which)."""

    def on_statustext(self, callback: Callable[[Statustext], None]) -> Unsubscribe: ...

    def on_autopilot_restart(self, callback: Callable[[str], None]) -> Unsubscribe: ...

    def record_traffic(self, write_frame: Callable[[bytes], None]) -> Unsubscribe:
        """Every frame received and sent, as bytes, in order (the .tlog)."""

    # ---------------------------------------------------------------- outputs
    def batched(self) -> AbstractContextManager[None]: ...

    def send_attitude_target(self, time_boot_ms: int, quat_wxyz: Sequence[float],
                             thrust: float, body_rates: Sequence[float] | None = None,
                             type_mask: int | None = None) -> None: ...

    def send_named_value_float(self, time_boot_ms: int, name: str, value: float) -> None: ...

    def send_named_value_int(self, time_boot_ms: int, name: str, value: int) -> None: ...

    def send_statustext(self, severity: int, text: str) -> int: ...

    # ---------------------------------------------------------------- lockstep tick gate
    @property
    def tick_gate(self) -> bool: ...

    @tick_gate.setter
    def tick_gate(self, on: bool) -> None: ...

    def release_tick_gate(self, everything: bool = False) -> None: ...

    # ---------------------------------------------------------------- requests
    async def set_mode(self, name: str, *, confirm_timeout_s: float = 3.0,
                       **command_kwargs: Any) -> CommandResult: ...

    async def request_autopilot_version(self, timeout_s: float) -> AutopilotVersion | None: ...

    async def set_message_interval(self, msg: str | int, rate_hz: float,
                                   **command_kwargs: Any) -> CommandResult: ...

    async def configure_streams(self, rates_hz: Mapping[str, float], *,
                                measure_s: float = 1.0, min_fraction: float = 0.8
                                ) -> list[StreamCheck]: ...

    async def param_get(self, name: str, *, timeout_s: float = 1.0,
                        retries: int = 2) -> ParamValue: ...


__all__ = [
    "AttitudeSample", "AutopilotIdentity", "AutopilotPort", "AutopilotVersion", "HeartbeatState",
    "ImuSample", "ModeAccepted", "NamedInt", "PositionStamp", "Statustext", "Unsubscribe",
]
