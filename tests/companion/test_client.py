"""companion/client.py against a real ControlServer on a temporary socket: typed results for
each request and one typed error per error code of the control socket."""

from __future__ import annotations

import pytest

from companion.client import (
    CompanionBadRequest,
    CompanionClient,
    CompanionError,
    CompanionRefused,
    CompanionStatus,
    CompanionTimeout,
    NoCompanion,
    ServoReply,
)
from companion.link.control_socket import ControlRefused, ControlServer, ControlUnavailable
from companion.link.mavlink_link import CMD_COMPONENT_ARM_DISARM, CommandResult

pytestmark = pytest.mark.timeout(30)


def _server(path) -> tuple[ControlServer, list]:
    server = ControlServer(path)
    seen: list = []

    async def arm(args):
        seen.append(("arm", args))
        return CommandResult(CMD_COMPONENT_ARM_DISARM, 2, 1, 0.05,
                             statustexts=[(3, "Arming denied: no GPS")]).to_dict()

    async def mode(args):
        seen.append(("mode", args))
        if args["name"] == "warp":
            raise ValueError("unknown px4 flight mode 'warp'")
        return CommandResult(176, 0, 1, 0.2, confirmed=True, detail="mode is now AUTO.LAND"
                             ).to_dict()

    async def engage(_args):
        raise ControlRefused("the autopilot is not armed")

    async def disengage(_args):
        return {"state": "ready", "detail": "streaming a level setpoint"}

    async def status(_args):
        return {"companion": {"state": "ready", "last_step_t": 1.5}, "link": {"url": "x"}}

    async def takeoff(_args):
        raise ControlUnavailable("the companion has no autopilot on its link")

    for op, fn in (("arm", arm), ("mode", mode), ("engage", engage),
                   ("disengage", disengage), ("status", status), ("takeoff", takeoff)):
        server.register(op, fn)
    return server, seen


async def test_forwarded_commands_return_the_autopilots_result(tmp_path):
    server, seen = _server(tmp_path / "c.sock")
    async with server, CompanionClient(server.path) as companion:
        denied = await companion.arm()
        landed = await companion.mode("land")
    assert isinstance(denied, CommandResult) and not denied.accepted
    assert denied.statustexts == [(3, "Arming denied: no GPS")]
    assert landed.ok and landed.detail == "mode is now AUTO.LAND"
    assert seen == [("arm", {"force": False}), ("mode", {"name": "land"})]


async def test_companion_answers_are_typed(tmp_path):
    server, _ = _server(tmp_path / "c.sock")
    async with server, CompanionClient(server.path) as companion:
        assert await companion.running()
        reply = await companion.disengage()
        status = await companion.status()
    assert reply == ServoReply("ready", "streaming a level setpoint")
    assert reply.describe() == "companion state: ready (streaming a level setpoint)"
    assert isinstance(status, CompanionStatus) and status.state == "ready"
    assert status.companion["last_step_t"] == 1.5 and status.link == {"url": "x"}
    assert status.raw == {"companion": status.companion, "link": status.link}


async def test_each_error_code_raises_its_own_error(tmp_path):
    server, _ = _server(tmp_path / "c.sock")
    async with server, CompanionClient(server.path) as companion:
        with pytest.raises(CompanionRefused, match="not armed"):
            await companion.engage()
        with pytest.raises(CompanionBadRequest, match="warp"):
            await companion.mode("warp")
        with pytest.raises(CompanionError, match="no autopilot") as unavailable:
            await companion.takeoff(3.0)
        assert unavailable.value.code == "unavailable"
        with pytest.raises(CompanionTimeout):
            await companion.mode("land", timeout_s=0.0)


async def test_no_companion(tmp_path):
    client = CompanionClient(tmp_path / "nobody.sock")
    assert not await client.running()
    with pytest.raises(NoCompanion):
        async with client:
            pass
