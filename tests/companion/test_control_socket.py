"""The local control socket: protocol, permissions, errors, and forwarding to the link."""

from __future__ import annotations

import asyncio
import json
import os
import stat

import pytest

from companion.link.control_socket import (
    ControlClient,
    ControlError,
    ControlRefused,
    ControlServer,
    default_socket_path,
    is_companion_running,
    register_link_commands,
)
from companion.link.mavlink_link import MavlinkLink

try:
    from tests.companion.fake_autopilot import FakeAutopilot, Script, free_udp_port
except ImportError:  # pragma: no cover
    from fake_autopilot import FakeAutopilot, Script, free_udp_port

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def sock_path(tmp_path):
    return tmp_path / "c.sock"


async def test_default_path_honours_env(monkeypatch, tmp_path):
    monkeypatch.setenv("IBVS_CONTROL_SOCKET", str(tmp_path / "x.sock"))
    assert default_socket_path() == tmp_path / "x.sock"
    monkeypatch.delenv("IBVS_CONTROL_SOCKET")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert default_socket_path() == tmp_path / "ibvs" / "companion.sock"
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "missing"))
    assert str(default_socket_path()).startswith(f"/tmp/ibvs-{os.getuid()}")


async def test_owner_only_permissions(tmp_path):
    path = tmp_path / "d" / "c.sock"
    async with ControlServer(path):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
    assert not path.exists()  # removed on close


async def test_ping_ops_and_handlers(sock_path):
    server = ControlServer(sock_path)

    async def engage(args):
        raise ControlRefused("the autopilot is not armed")

    async def status(args):
        return {"companion": {"state": "ready"}}

    async def broken(args):
        raise RuntimeError("boom")

    async def picky(args):
        raise ValueError("alt_m must be a number")

    for op, fn in (("engage", engage), ("status", status), ("broken", broken),
                   ("picky", picky)):
        server.register(op, fn)
    async with server, ControlClient(sock_path) as client:
        assert (await client.request("ping"))["pid"] == os.getpid()
        assert "engage" in (await client.request("ops"))["ops"]
        assert (await client.request("status"))["companion"]["state"] == "ready"
        for op, code, words in (("engage", "refused", "not armed"),
                                ("nope", "unknown_op", "supports"),
                                ("broken", "error", "boom"),
                                ("picky", "bad_request", "alt_m")):
            with pytest.raises(ControlError) as info:
                await client.request(op)
            assert info.value.code == code and words in str(info.value)
        # the connection survives every error above
        assert (await client.request("ping"))["pong"] is True
    assert server.requests_served >= 6


async def test_malformed_lines_get_an_answer(sock_path):
    async with ControlServer(sock_path):
        reader, writer = await asyncio.open_unix_connection(str(sock_path))
        for line in (b"not json\n", b"[1,2]\n", b'{"op": "ping", "args": 3}\n', b"\xff\xfe\n"):
            writer.write(line)
            await writer.drain()
            resp = json.loads(await reader.readline())
            assert resp["ok"] is False and resp["code"] == "bad_request"
        writer.write(b"x" * (70 * 1024) + b"\n")  # over the 64 KiB line limit
        await writer.drain()
        resp = json.loads(await reader.readline())
        assert resp["code"] == "bad_request"
        writer.close()


async def test_running_detection_and_stale_socket(sock_path):
    assert not await is_companion_running(sock_path)
    async with ControlServer(sock_path):
        assert await is_companion_running(sock_path)
        second = ControlServer(sock_path)
        with pytest.raises(ControlError, match="already running"):
            await second.start()
        await second.close()  # must not remove the first companion's socket
        assert await is_companion_running(sock_path)
    # a socket file left by a crashed companion is replaced
    import socket as _socket
    s = _socket.socket(_socket.AF_UNIX)
    s.bind(str(sock_path))
    s.close()
    assert sock_path.exists() and not await is_companion_running(sock_path)
    async with ControlServer(sock_path):
        assert await is_companion_running(sock_path)


async def test_client_without_companion(sock_path):
    with pytest.raises(ControlError) as info:
        async with ControlClient(sock_path):
            pass
    assert info.value.code == "no_companion"


async def test_client_timeout(sock_path):
    server = ControlServer(sock_path)

    async def slow(args):
        await asyncio.sleep(5)
        return {}

    server.register("slow", slow)
    async with server, ControlClient(sock_path) as client:
        with pytest.raises(ControlError) as info:
            await client.request("slow", timeout_s=0.2)
        assert info.value.code == "timeout"


async def test_forwarded_commands_report_the_autopilot_ack(sock_path):
    port = free_udp_port()
    fake = FakeAutopilot(port, "px4", script=Script(deny_arm_text="Arming denied: no GPS"))
    fake.start()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}")
    try:
        await link.connect(5.0)
        server = ControlServer(sock_path)
        register_link_commands(server, link)
        async with server, ControlClient(sock_path) as client:
            res = await client.request("mode", {"name": "land"})
            assert res["result_name"] == "ACCEPTED" and res["confirmed"] is True
            res = await client.request("arm", {})
            assert res["result_name"] == "TEMPORARILY_REJECTED"
            assert any("no GPS" in t for _, t in res["statustexts"])
            with pytest.raises(ControlError) as info:
                await client.request("mode", {"name": "warp_speed"})
            assert info.value.code == "bad_request" and "known modes" in str(info.value)
            with pytest.raises(ControlError):
                await client.request("takeoff", {"alt_m": "high"})
    finally:
        await link.close()
        fake.stop()


async def test_forwarded_command_without_autopilot_is_unavailable(sock_path):
    link = MavlinkLink(f"udpin:127.0.0.1:{free_udp_port()}")
    await link.open()
    try:
        server = ControlServer(sock_path)
        register_link_commands(server, link, autopilot_wait_s=0.3)
        async with server, ControlClient(sock_path) as client:
            with pytest.raises(ControlError) as info:
                await client.request("arm", {})
            assert info.value.code == "unavailable" and "no autopilot" in str(info.value)
    finally:
        await link.close()


async def test_never_replaces_a_file_that_is_not_a_socket(sock_path):
    sock_path.write_text("precious")
    with pytest.raises(ControlError, match="not a socket"):
        await ControlServer(sock_path).start()
    assert sock_path.read_text() == "precious"


# ------------------------------------------------------------------ strict requests, one owner


async def _echo(args):
    return dict(args)


@pytest.mark.parametrize("line, words", [
    (b'{"op": "arm", "args": {"force": "false"}}', "'force'"),  # a string is not a boolean
    (b'{"op": "arm", "args": {"force": 0}}', "'force'"),
    (b'{"op": "arm", "args": {"forse": true}}', "unknown argument 'forse'"),
    (b'{"op": "takeoff", "args": {"alt_m": true}}', "'alt_m'"),
    (b'{"op": "takeoff", "args": {"alt_m": "3"}}', "'alt_m'"),
    (b'{"op": "takeoff", "args": {"alt_m": -1}}', "'alt_m'"),
    (b'{"op": "mode", "args": {"name": 7}}', "'name'"),
    (b'{"op": "engage", "args": {"now": true}}', "unknown argument 'now'"),
    (b'{"op": "arm", "id": [1]}', '"id"'),
    (b'{"op": "arm", "extra": 1}', "extra"),
    (b'[' * 40000 + b']' * 40000, "nested deeper"),
    (b'{"op": "arm", "args": {"force": ' + b'[' * 5000 + b']' * 5000 + b'}}', "nested deeper"),
])
async def test_mistyped_or_hostile_requests_are_bad_requests_naming_the_field(sock_path, line,
                                                                              words):
    server = ControlServer(sock_path)
    for op in ("arm", "takeoff", "mode", "engage"):
        server.register(op, _echo)
    resp = await server.handle_line(line)
    assert resp["ok"] is False and resp["code"] == "bad_request", resp
    assert words in resp["error"], resp


async def test_typed_arguments_reach_the_handler_as_their_types(sock_path):
    server = ControlServer(sock_path)
    server.register("arm", _echo)
    server.register("takeoff", _echo)
    assert (await server.handle_line(b'{"op": "arm"}'))["result"] == {"force": False}
    assert (await server.handle_line(b'{"op": "arm", "args": {"force": true}}')
            )["result"] == {"force": True}
    assert (await server.handle_line(b'{"op": "takeoff", "args": {"alt_m": 3}}')
            )["result"] == {"alt_m": 3.0}


async def test_a_second_server_never_takes_over_a_silent_one(sock_path):
    """The first companion holds the lock even while it does not answer: the second fails to
    start and leaves the first one's socket in place."""
    first = ControlServer(sock_path)

    async def stalled(args):  # a busy companion: its ping answers after any client gave up
        await asyncio.sleep(30)
        return {}

    first.register("ping", stalled)
    await first.start()
    try:
        assert not await is_companion_running(sock_path, timeout_s=0.2)
        second = ControlServer(sock_path)
        with pytest.raises(ControlError, match="already running"):
            await second.start()
        await second.close()
        assert sock_path.exists()
    finally:
        await first.close()
    assert not sock_path.exists()
    async with ControlServer(sock_path):  # the lock is free again
        assert await is_companion_running(sock_path)


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                     lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.binary(max_size=200) | _json.map(lambda v: json.dumps(v).encode())
       | st.fixed_dictionaries({"op": st.sampled_from(["arm", "takeoff", "mode", "ping", "x"]),
                                "args": _json}).map(lambda v: json.dumps(v).encode()))
def test_any_line_gets_an_answer_and_never_an_exception(tmp_path, raw):
    server = ControlServer(tmp_path / "f.sock")
    for op in ("arm", "takeoff", "mode"):
        server.register(op, _echo)
    resp = asyncio.run(server.handle_line(raw))
    assert isinstance(resp, dict) and isinstance(resp.get("ok"), bool)
    json.dumps(resp, default=str)
