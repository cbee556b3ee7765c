"""Reading and setting the autopilot's parameters (PARAM_REQUEST_READ / PARAM_SET, checked
against the PARAM_VALUE echo), with each dialect's encoding from `companion.link.params`."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from companion.link.params import (
    ParamEncodingError,
    ParamValue,
    decode_value,
    encode_value,
    values_equal,
)
from companion.link.port import AutopilotIdentity
from companion.link.protocol import LinkError, ParamRejected, ParamTimeout
from companion.link.subscriptions import Subscriptions

Send = Callable[[Callable[[Any], None]], None]


class ParameterClient:
    def __init__(self, send: Send, target: Callable[[], tuple[int, int]],
                 identity: Callable[[], AutopilotIdentity | None],
                 subscriptions: Subscriptions) -> None:
        self._send = send
        self._target = target
        self._identity = identity
        self._subs = subscriptions
        self._types: dict[str, int] = {}  # parameter name -> MAV_PARAM_TYPE seen

    def on_param_value(self, msg: Any, now: float) -> None:
        self._types[msg.param_id] = int(msg.param_type)

    def _require_identity(self) -> AutopilotIdentity:
        ident = self._identity()
        if ident is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        return ident

    async def param_get(self, name: str, *, timeout_s: float = 1.0,
                        retries: int = 2) -> ParamValue:
        """PARAM_REQUEST_READ by name; raises ParamTimeout when the autopilot stays silent."""
        self._require_identity()
        if not 0 < len(name) <= 16:
            raise ValueError(f"parameter names are 1..16 characters, got {name!r}")
        ts, tc = self._target()
        for _ in range(retries + 1):
            waiting = asyncio.ensure_future(self._subs.wait_message(
                "PARAM_VALUE", timeout_s, lambda m: m.param_id == name))
            await asyncio.sleep(0)  # subscribe before sending
            self._send(lambda mav: mav.param_request_read_send(ts, tc, name.encode(), -1))
            msg = await waiting
            if msg is not None:
                return self._decode(msg)
        raise ParamTimeout(f"the autopilot did not answer for parameter {name} "
                           f"({retries + 1} requests): it may not exist in this firmware")

    def _decode(self, msg: Any) -> ParamValue:
        ident = self._require_identity()
        value = decode_value(ident.dialect, float(msg.param_value), int(msg.param_type))
        return ParamValue(msg.param_id, value, int(msg.param_type), int(msg.param_index),
                          int(msg.param_count))

    async def param_set(self, name: str, value: float, param_type: int | None = None, *,
                        timeout_s: float = 1.0, retries: int = 2) -> ParamValue:
        """PARAM_SET with the parameter's stored type, checked against the PARAM_VALUE echo.

        The type comes from `param_type`, else from an earlier PARAM_VALUE, else it is read
        first (PX4 ignores a PARAM_SET of the wrong type without a word)."""
        ident = self._require_identity()
        if param_type is None:
            param_type = self._types.get(name)
        if param_type is None:
            param_type = (await self.param_get(name, timeout_s=timeout_s)).param_type
        try:
            raw = encode_value(ident.dialect, value, param_type)
        except ParamEncodingError as exc:
            raise LinkError(f"{name}: {exc}") from None
        ts, tc = self._target()
        for _ in range(retries + 1):
            waiting = asyncio.ensure_future(self._subs.wait_message(
                "PARAM_VALUE", timeout_s, lambda m: m.param_id == name))
            await asyncio.sleep(0)
            self._send(lambda mav: mav.param_set_send(ts, tc, name.encode(), raw, param_type))
            msg = await waiting
            if msg is None:
                continue
            echoed = self._decode(msg)
            if values_equal(echoed.value, value, echoed.param_type):
                return echoed
            raise ParamRejected(f"{name}: asked for {value}, the autopilot kept {echoed.value}")
        raise ParamTimeout(f"no answer to setting {name} = {value} (unknown parameter, or "
                           "wrong type)")
