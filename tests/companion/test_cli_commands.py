"""`ibvs mode/arm/disarm/takeoff/status/engage/disengage`: outcomes and exit codes, against
the fake autopilot over loopback on non-default ports, directly and through a companion's
control socket. (Against the stand-in: tests/companion/test_cli_sim.py.)"""

from __future__ import annotations

import asyncio
import threading

import pytest

from companion.cli import main
from companion.cli_commands._common import (
    EXIT_LINK,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_TIMEOUT,
    EXIT_USAGE,
)
from companion.link.control_socket import ControlRefused, ControlServer, register_link_commands
from companion.link.mavlink_link import CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, MavlinkLink

try:
    from tests.companion.fake_autopilot import FakeAutopilot, Script, free_udp_port
except ImportError:  # pragma: no cover
    from fake_autopilot import FakeAutopilot, Script, free_udp_port

pytestmark = pytest.mark.timeout(90)


@pytest.fixture(autouse=True)
def no_companion(monkeypatch, tmp_path):
    """Every test gets its own control-socket path (no companion unless the test starts one)."""
    path = tmp_path / "ctl.sock"
    monkeypatch.setenv("IBVS_CONTROL_SOCKET", str(path))
    return path


def _fake(dialect="px4", **script):
    port = free_udp_port()
    return FakeAutopilot(port, dialect, script=Script(**script)), f"udpin:127.0.0.1:{port}"


def test_mode_accepted_and_confirmed(capsys):
    fake, url = _fake()
    with fake:
        assert main(["mode", "land", "--connect", url]) == EXIT_OK
        assert main(["mode", "position", "--connect", url]) == EXIT_OK
    out = capsys.readouterr().out
    assert "ACCEPTED" in out and "mode is now POSCTL" in out


def test_mode_aliases_per_dialect(capsys):
    fake, url = _fake("ardupilot")
    with fake:
        assert main(["mode", "offboard", "--connect", url]) == EXIT_OK
        assert fake.mode.name == "guided_nogps"
        assert main(["mode", "hold", "--connect", url]) == EXIT_OK
        assert fake.mode.name == "loiter"
    assert "mode is now LOITER" in capsys.readouterr().out


def test_unknown_mode_is_bad_usage(capsys):
    assert main(["mode", "warp", "--connect", "udpin:127.0.0.1:9"]) == EXIT_USAGE
    assert "unknown flight mode 'warp'" in capsys.readouterr().err


def test_mode_of_the_other_dialect_is_bad_usage(capsys):
    fake, url = _fake("px4")
    with fake:
        assert main(["mode", "guided_nogps", "--connect", url]) == EXIT_USAGE
    assert "unknown px4 flight mode" in capsys.readouterr().err


def test_arm_denied_prints_the_reason(capsys):
    fake, url = _fake(deny_arm_text="Arming denied: Resolve system health failures")
    with fake:
        assert main(["arm", "--connect", url]) == EXIT_REFUSED
        assert main(["arm", "--force", "--connect", url]) == EXIT_OK
        assert main(["disarm", "--connect", url]) == EXIT_OK
    err = capsys.readouterr().err
    assert "REFUSED" in err and "Resolve system health failures" in err


def test_offboard_refused_when_armed_without_setpoints(capsys):
    fake, url = _fake()
    with fake:
        assert main(["arm", "--connect", url]) == EXIT_OK
        assert main(["mode", "offboard", "--connect", url]) == EXIT_REFUSED
    assert "Switching to OFFBOARD is currently not available" in capsys.readouterr().err


def test_takeoff(capsys):
    fake, url = _fake()
    with fake:
        assert main(["takeoff", "--alt", "3", "--connect", url]) == EXIT_REFUSED  # disarmed
        assert main(["arm", "--connect", url]) == EXIT_OK
        assert main(["takeoff", "--alt", "3", "--connect", url]) == EXIT_OK
        assert fake.params["MIS_TAKEOFF_ALT"][0] == pytest.approx(3.0)
    assert "taking off" in capsys.readouterr().out
    assert main(["takeoff", "--alt", "0", "--connect", url]) == EXIT_USAGE


def test_no_answer_is_timed_out(capsys):
    fake, url = _fake(silent_commands={CMD_COMPONENT_ARM_DISARM})
    with fake:
        assert main(["arm", "--connect", url]) == EXIT_TIMEOUT
    assert "no answer from the autopilot after 4 tries" in capsys.readouterr().err


def test_accepted_but_heartbeat_never_confirms_is_timed_out(capsys):
    fake, url = _fake(ack_without_change={CMD_DO_SET_MODE})
    with fake:
        assert main(["mode", "land", "--confirm-timeout", "0.5", "--connect", url]) == \
            EXIT_TIMEOUT
    assert "still shows" in capsys.readouterr().err


def test_no_autopilot_is_link_error(capsys):
    url = f"udpin:127.0.0.1:{free_udp_port()}"
    assert main(["status", "--wait", "0.3", "--connect", url]) == EXIT_LINK
    assert "no autopilot HEARTBEAT" in capsys.readouterr().err
    assert main(["arm", "--connect", "udpin:nonsense"]) == EXIT_USAGE


def test_status_direct(capsys):
    fake, url = _fake()
    with fake:
        assert main(["status", "--listen", "0.3", "--connect", url]) == EXIT_OK
    out = capsys.readouterr().out
    assert "companion: not running" in out and "AUTO.LOITER" in out and "disarmed" in out


def test_engage_without_companion(capsys):
    assert main(["engage"]) == EXIT_LINK
    assert "no companion is running" in capsys.readouterr().err

# ------------------------------------------------------------------ through a companion


class CompanionThread:
    """A minimal companion in a thread: a link to the fake plus a control socket."""

    def __init__(self, url: str, socket_path) -> None:
        self.url = url
        self.socket_path = socket_path
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.state = "ready"
        self._stop: asyncio.Event | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._main())
        except BaseException as exc:  # surfaced by __enter__
            self.error = exc
            self.ready.set()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        link = MavlinkLink(self.url)
        await link.connect(5.0)
        server = ControlServer(self.socket_path)
        register_link_commands(server, link)

        async def engage(args):
            if not (link.heartbeat and link.heartbeat.armed):
                raise ControlRefused("the autopilot is not armed")
            self.state = "engaged"
            return {"state": self.state}

        async def disengage(args):
            self.state = "ready"
            return {"state": self.state, "detail": "streaming a level setpoint"}

        async def status(args):
            return {"companion": {"state": self.state}, "link": link.snapshot()}

        for op, fn in (("engage", engage), ("disengage", disengage), ("status", status)):
            server.register(op, fn)
        async with server:
            self.ready.set()
            await self._stop.wait()
        await link.close()

    def __enter__(self) -> CompanionThread:
        self.thread.start()
        self.ready.wait(10)
        if self.error:
            raise self.error
        return self

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(5)


def test_commands_go_through_a_running_companion(no_companion, capsys):
    fake, url = _fake(deny_arm_text="Arming denied: no GPS")
    with fake, CompanionThread(url, no_companion):
        assert main(["mode", "land"]) == EXIT_OK
        assert fake.mode.name == "land"
        assert main(["arm"]) == EXIT_REFUSED
        assert main(["engage"]) == EXIT_REFUSED  # the companion refuses: not armed
        assert main(["arm", "--force"]) == EXIT_OK
        assert main(["engage"]) == EXIT_OK
        assert main(["status"]) == EXIT_OK
        assert main(["disengage"]) == EXIT_OK
        # a --connect that would share the companion's port is refused
        assert main(["arm", "--connect", "udpin:0.0.0.0:14540"]) == EXIT_LINK
    out, err = capsys.readouterr()
    assert "through the running companion" in out
    assert "companion: engaged" in out and "mode AUTO.LAND" in out
    assert "no GPS" in err and "not armed" in err and "owns the autopilot link" in err
