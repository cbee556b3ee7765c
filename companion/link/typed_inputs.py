"""The port's typed inputs over the link's subscriptions: each callback gets a frozen
sample (`companion.link.samples`) instead of a pymavlink message."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from companion.link import samples
from companion.link.batching import WriteBuffer
from companion.link.port import (
    AttitudeSample,
    HeartbeatState,
    ImuSample,
    NamedInt,
    PositionStamp,
    Statustext,
    Unsubscribe,
)
from companion.link.subscriptions import Subscriptions


def _all(unsubscribes: Iterable[Unsubscribe]) -> Unsubscribe:
    unsubscribes = list(unsubscribes)

    def unsubscribe() -> None:
        for unsub in unsubscribes:
            unsub()
    return unsubscribe


class TypedInputs:
    def __init__(self, subscriptions: Subscriptions, heartbeat: Callable[[], HeartbeatState],
                 sent: WriteBuffer) -> None:
        self._subs = subscriptions
        self._heartbeat = heartbeat
        self._sent = sent

    def _typed(self, name: str, convert: Callable[[Any], Any],
               callback: Callable[[Any], None]) -> Unsubscribe:
        return self._subs.subscribe(name, lambda msg: callback(convert(msg)))

    def on_heartbeat(self, callback: Callable[[HeartbeatState], None]) -> Unsubscribe:
        """The autopilot's HEARTBEAT state, after each HEARTBEAT."""
        return self._typed("HEARTBEAT", lambda _: self._heartbeat(), callback)

    def on_attitude(self, callback: Callable[[AttitudeSample], None]) -> Unsubscribe:
        """ATTITUDE_QUATERNION and ATTITUDE (both, as they arrive)."""
        return _all([
            self._typed("ATTITUDE_QUATERNION", samples.attitude_from_quaternion, callback),
            self._typed("ATTITUDE", samples.attitude_from_euler, callback)])

    def on_imu(self, callback: Callable[[ImuSample], None]) -> Unsubscribe:
        return self._typed("HIGHRES_IMU", samples.imu_sample, callback)

    def on_local_position(self, callback: Callable[[PositionStamp], None]) -> Unsubscribe:
        return self._typed("LOCAL_POSITION_NED", samples.position_stamp, callback)

    def on_named_int(self, callback: Callable[[NamedInt], None]) -> Unsubscribe:
        """NAMED_VALUE_INTs from the autopilot and from any other system or component (each
        sample says which)."""
        def any_source(msg: Any) -> None:
            if msg.get_type() == "NAMED_VALUE_INT":
                callback(samples.named_int(msg, from_autopilot=False))
        return _all([self._typed("NAMED_VALUE_INT", samples.named_int, callback),
                     self._subs.subscribe("@any", any_source)])

    def on_statustext(self, callback: Callable[[Statustext], None]) -> Unsubscribe:
        return self._typed("STATUSTEXT", samples.statustext, callback)

    def record_traffic(self, write_frame: Callable[[bytes], None]) -> Unsubscribe:
        """Every frame received (decoded or not) and sent, as bytes, in order (the .tlog)."""
        listeners = self._sent.listeners
        listeners.append(write_frame)

        def stop_sent() -> None:
            if write_frame in listeners:
                listeners.remove(write_frame)
        return _all([self._subs.subscribe_raw(write_frame), stop_sent])
