"""Commands to the autopilot (docs/WIRE.md §4.3, command discipline).

`CommandChannel`: COMMAND_LONG with retries and `confirmation` counting up, matched
COMMAND_ACKs (IN_PROGRESS waits, TEMPORARILY_REJECTED retried on request), and the
STATUSTEXTs that came with a refusal. `VehicleCommands`: modes (`companion.link.modes`),
arm/disarm and takeoff the way each autopilot expects them, confirmed by the next HEARTBEATs.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from companion.dialect import Dialect
from companion.link import modes
from companion.link.autopilot_texts import AutopilotTexts
from companion.link.params import PARAM_REAL32, ParamValue
from companion.link.port import AutopilotIdentity, HeartbeatState, ModeAccepted
from companion.link.protocol import (
    ARDUPILOT_FORCE_ARM_MAGIC,
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_TAKEOFF,
    PX4_FORCE_MAGIC,
    RESULT_ACCEPTED,
    RESULT_IN_PROGRESS,
    RESULT_TEMPORARILY_REJECTED,
    LinkError,
)
from companion.link.results import CommandResult
from companion.link.subscriptions import Subscriptions
from companion.link.timeouts import wait_within

log = logging.getLogger("companion.link")

Send = Callable[[Callable[[Any], None]], None]


class CommandChannel:
    """COMMAND_LONG out, COMMAND_ACK in."""

    def __init__(self, send: Send, target: Callable[[], tuple[int, int]],
                 our_ids: Callable[[], tuple[int, int]], now: Callable[[], float],
                 texts: AutopilotTexts) -> None:
        self._send = send
        self._target = target
        self._our_ids = our_ids
        self._now = now
        self._texts = texts
        self._ack_waiters: list[tuple[int, asyncio.Future]] = []
        self._locks: dict[int, asyncio.Lock] = {}
        self.mode_requested: str | None = None  # the mode of our last DO_SET_MODE
        self.mode_accepted: ModeAccepted | None = None

    def on_ack(self, msg: Any, now: float) -> None:
        # target ids are MAVLink 2 extensions: absent (0, "anyone") from a MAVLink 1 ACK
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        our_system, our_component = self._our_ids()
        if tsys not in (0, our_system) or tcomp not in (0, our_component):
            return  # an ACK for another client on the same link
        if (msg.command == CMD_DO_SET_MODE and int(msg.result) == RESULT_ACCEPTED
                and self.mode_requested is not None):
            # noted here, as the ACK is handled, not when set_mode() resumes: a lockstep
            # run then knows it at the same tick every time
            self.mode_accepted = ModeAccepted(self.mode_requested, self._now())
        for command, fut in list(self._ack_waiters):
            if command == msg.command and not fut.done():
                fut.set_result(msg)

    def cancel_waiters(self) -> None:
        for _, fut in self._ack_waiters:
            if not fut.done():
                fut.cancel()
        self._ack_waiters.clear()

    async def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        ack_timeout_s: float = 1.0,
        retries: int = 3,
        in_progress_timeout_s: float = 5.0,
        temporarily_rejected_retries: int = 0,
        statustext_grace_s: float = 0.3,
    ) -> CommandResult:
        """Send COMMAND_LONG and await its COMMAND_ACK.

        Resends after `ack_timeout_s` without an answer, at most `retries` times, with
        `confirmation` counting up. IN_PROGRESS keeps waiting up to `in_progress_timeout_s`.
        TEMPORARILY_REJECTED is retried after 0.5 s `temporarily_rejected_retries` times.
        On a refusal the STATUSTEXTs the autopilot sent with it are in the result.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes 7 params, got {len(params)}")
        ts, tc = self._target()
        lock = self._locks.setdefault(command, asyncio.Lock())
        async with lock:
            loop = asyncio.get_running_loop()
            start = self._now()
            attempts = 0
            confirmation = 0
            result: int | None = None
            rejected_left = temporarily_rejected_retries
            sends_left = retries + 1
            while sends_left > 0:
                fut: asyncio.Future = loop.create_future()
                waiter = (command, fut)
                self._ack_waiters.append(waiter)
                try:
                    self._send(lambda mav, c=confirmation: mav.command_long_send(
                        ts, tc, command, c, *p))
                    attempts += 1
                    sends_left -= 1
                    confirmation = min(confirmation + 1, 255)
                    ack = await self._await_ack(fut, ack_timeout_s, in_progress_timeout_s,
                                                command)
                finally:
                    with contextlib.suppress(ValueError):
                        self._ack_waiters.remove(waiter)
                if ack is None:
                    continue  # no answer: resend
                result = int(ack.result)
                if result == RESULT_TEMPORARILY_REJECTED and rejected_left > 0:
                    rejected_left -= 1
                    sends_left = max(sends_left, 1)
                    await asyncio.sleep(0.5)
                    continue
                break
            if result not in (None, RESULT_ACCEPTED) and statustext_grace_s > 0:
                await asyncio.sleep(statustext_grace_s)  # PX4 sends the reason around the ACK
            texts = self._texts.statustexts(since_s=start - 0.05)
            return CommandResult(command, result, attempts, self._now() - start,
                                 texts if result != RESULT_ACCEPTED else
                                 [t for t in texts if t[0] <= 4])

    async def _await_ack(self, fut: asyncio.Future, ack_timeout_s: float,
                         in_progress_timeout_s: float, command: int) -> Any | None:
        try:
            ack = await wait_within(asyncio.shield(fut), ack_timeout_s)
        except asyncio.TimeoutError:
            return None
        if int(ack.result) != RESULT_IN_PROGRESS:
            return ack
        deadline = self._now() + in_progress_timeout_s
        while self._now() < deadline:  # IN_PROGRESS: the final ACK follows, no resend
            fut2: asyncio.Future = asyncio.get_running_loop().create_future()
            waiter = (command, fut2)
            self._ack_waiters.append(waiter)
            try:
                ack2 = await wait_within(fut2, max(0.01, deadline - self._now()))
            except asyncio.TimeoutError:
                return ack
            finally:
                with contextlib.suppress(ValueError):
                    self._ack_waiters.remove(waiter)
            if int(ack2.result) != RESULT_IN_PROGRESS:
                return ack2
        return ack


class VehicleCommands:
    """Mode, arming and takeoff, each confirmed by what the autopilot reports next."""

    def __init__(self, channel: CommandChannel, subscriptions: Subscriptions, *,
                 identity: Callable[[], AutopilotIdentity | None],
                 heartbeat: Callable[[], HeartbeatState | None],
                 landed_state: Callable[[], int | None],
                 age_s: Callable[[str], float],
                 now: Callable[[], float],
                 set_message_interval: Callable[..., Awaitable[CommandResult]],
                 param_set: Callable[..., Awaitable[ParamValue]]) -> None:
        self._channel = channel
        self._subs = subscriptions
        self._identity = identity
        self._heartbeat = heartbeat
        self._landed_state = landed_state
        self._age_s = age_s
        self._now = now
        self._set_message_interval = set_message_interval
        self._param_set = param_set

    async def wait_heartbeat_state(self, predicate: Callable[[HeartbeatState], bool],
                                   timeout_s: float) -> HeartbeatState | None:
        """The first autopilot HEARTBEAT (current one included) satisfying `predicate`."""
        hb = self._heartbeat()
        if hb is not None and predicate(hb):
            return hb
        deadline = self._now() + timeout_s
        while self._now() < deadline:
            msg = await self._subs.wait_message("HEARTBEAT", max(0.01, deadline - self._now()))
            if msg is None:
                break
            hb = self._heartbeat()
            if hb is not None and predicate(hb):
                return hb
        return None

    def resolve_mode(self, name: str) -> modes.ModeInfo:
        """A mode name/alias of the connected autopilot's dialect (raises modes.ModeError)."""
        ident = self._identity()
        if ident is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        return modes.resolve(ident.dialect, name)

    async def set_mode(self, name: str, *, confirm_timeout_s: float = 3.0,
                       **command_kwargs: Any) -> CommandResult:
        """DO_SET_MODE to `name` (canonical name, alias or label of this dialect), then wait
        until the HEARTBEAT shows it. Raises modes.ModeError for an unknown name."""
        info = self.resolve_mode(name)
        p1, p2, p3 = info.set_mode_params()
        hb = self._heartbeat()
        if hb is not None and hb.armed:
            p1 = float(int(p1) | modes.MODE_FLAG_SAFETY_ARMED)  # as MAVSDK / QGC send it
        self._channel.mode_requested = info.name
        res = await self._channel.command_long(CMD_DO_SET_MODE, [p1, p2, p3], **command_kwargs)
        if res.accepted:
            shown = await self.wait_heartbeat_state(
                lambda h: h.mode is not None and h.mode.name == info.name, confirm_timeout_s)
            res.confirmed = shown is not None
            now_hb = self._heartbeat()
            now_label = now_hb.mode_label if now_hb else "unknown"
            res.detail = (f"mode is now {info.label}" if shown is not None else
                          f"accepted, but the HEARTBEAT still shows {now_label} after "
                          f"{confirm_timeout_s:g} s")
        return res

    async def arm(self, force: bool = False, *, confirm_timeout_s: float = 3.0,
                  **command_kwargs: Any) -> CommandResult:
        magic = 0.0
        if force:
            ident = self._identity()
            dialect = ident.dialect if ident else Dialect.PX4
            magic = float(PX4_FORCE_MAGIC if dialect == Dialect.PX4 else ARDUPILOT_FORCE_ARM_MAGIC)
        return await self._arm_disarm(True, magic, confirm_timeout_s, command_kwargs)

    async def disarm(self, force: bool = False, *, confirm_timeout_s: float = 3.0,
                     **command_kwargs: Any) -> CommandResult:
        return await self._arm_disarm(False, float(PX4_FORCE_MAGIC) if force else 0.0,
                                      confirm_timeout_s, command_kwargs)

    async def _arm_disarm(self, arm: bool, magic: float, confirm_timeout_s: float,
                          command_kwargs: dict) -> CommandResult:
        res = await self._channel.command_long(
            CMD_COMPONENT_ARM_DISARM, [1.0 if arm else 0.0, magic], **command_kwargs)
        if res.accepted:
            hb = await self.wait_heartbeat_state(lambda h: h.armed == arm, confirm_timeout_s)
            res.confirmed = hb is not None
            word = "armed" if arm else "disarmed"
            res.detail = (f"vehicle is {word}" if hb is not None else
                          f"accepted, but the HEARTBEAT does not show {word} after "
                          f"{confirm_timeout_s:g} s")
        return res

    async def takeoff(self, alt_m: float, *, confirm_timeout_s: float = 5.0,
                      **command_kwargs: Any) -> CommandResult:
        """Take off to `alt_m` above home, the way each autopilot expects it.

        PX4: MIS_TAKEOFF_ALT := alt_m, then NAV_TAKEOFF with NaN params (p7 would be AMSL).
        ArduPilot: NAV_TAKEOFF p7 = alt_m (needs an armed vehicle in GUIDED).
        Confirmed when the mode shows TAKEOFF or EXTENDED_SYS_STATE shows taking off / in air.
        """
        if not (math.isfinite(alt_m) and 0.5 <= alt_m <= 500.0):
            raise ValueError(f"takeoff altitude must be 0.5..500 m, got {alt_m}")
        ident = self._identity()
        if ident is None:
            raise LinkError("no autopilot yet: call wait_autopilot() first")
        if self._age_s("EXTENDED_SYS_STATE") > 2.0:
            with contextlib.suppress(LinkError):
                await self._set_message_interval("EXTENDED_SYS_STATE", 5.0)
        if ident.dialect == Dialect.PX4:
            try:
                await self._param_set("MIS_TAKEOFF_ALT", float(alt_m), PARAM_REAL32)
            except LinkError as exc:
                log.warning("could not set MIS_TAKEOFF_ALT: %s", exc)
            nan = float("nan")
            params = [nan, nan, nan, nan, nan, nan, nan]
        else:
            params = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(alt_m)]
        res = await self._channel.command_long(CMD_NAV_TAKEOFF, params, **command_kwargs)
        if res.accepted:
            deadline = self._now() + confirm_timeout_s
            ok = False
            while self._now() < deadline and not ok:
                hb = self._heartbeat()
                landed = self._landed_state()
                ok = (hb is not None and hb.mode is not None and hb.mode.name == "takeoff") or (
                    landed in (2, 3))
                if not ok:
                    await self._subs.wait_message("*", 0.1)
            res.confirmed = ok
            res.detail = ("vehicle is taking off" if ok else
                          f"accepted, but no sign of a takeoff after {confirm_timeout_s:g} s")
        return res
