"""Engage / disengage requests, answered by the state machine at the next step, and the
control socket (`companion.link.control_socket`) that carries them with `status` and the
forwarded link commands (mode/arm/disarm/takeoff)."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from companion.link.timeouts import wait_within
from companion.service import state_machine as sm
from companion.service.context import ServiceContext

log = logging.getLogger("companion.service")


class ServiceError(RuntimeError):
    """The service cannot start; the message says why in words."""


@dataclass
class PendingRequest:
    request: sm.Request
    future: asyncio.Future


class RequestQueue:
    """Requests wait here for the next step's state machine."""

    def __init__(self, before_engage: Callable[[], Awaitable[None]]) -> None:
        """`before_engage()` runs before an ENGAGE is queued (re-reading what blocks it)."""
        self._before_engage = before_engage
        self._pending: list[PendingRequest] = []

    def take(self) -> PendingRequest | None:
        return self._pending.pop(0) if self._pending else None

    async def request(self, request: sm.Request, timeout_s: float = 5.0) -> sm.Reply:
        """Engage/disengage through the state machine; the reply says what happened."""
        if request == sm.Request.ENGAGE:
            await self._before_engage()
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._pending.append(PendingRequest(request, fut))
        try:
            return await wait_within(fut, timeout_s)
        except asyncio.TimeoutError:
            return sm.Reply(request, False, "the companion's control loop did not answer in time")


async def start_control_socket(ctx: ServiceContext, requests: RequestQueue,
                               status: Callable[[], dict[str, Any]]) -> Any:
    """The control socket with the service's handlers; None when not in this build."""
    try:
        from companion.link.control_socket import (
            ControlError,
            ControlRefused,
            ControlServer,
            register_link_commands,
        )
    except ImportError:
        log.warning("control socket not available in this build")
        return None
    assert ctx.link is not None
    link = ctx.link
    server = ControlServer(ctx.svc.control_socket or None)
    register_link_commands(server, link)

    def handler(req: sm.Request):
        async def handle(args: dict[str, Any]) -> dict[str, Any]:
            reply = await requests.request(req)
            if not reply.accepted:
                raise ControlRefused(reply.message)
            return {"state": ctx.machine.state.value, "detail": reply.message}
        return handle

    async def status_handler(args: dict[str, Any]) -> dict[str, Any]:
        return {"companion": status(), "link": link.snapshot()}

    server.register("engage", handler(sm.Request.ENGAGE))
    server.register("disengage", handler(sm.Request.DISENGAGE))
    server.register("status", status_handler)
    try:
        await server.start()
    except ControlError as exc:
        raise ServiceError(str(exc)) from None
    return server
