"""`ibvs mode/arm/disarm/takeoff/status/engage/disengage`: outcomes and exit codes, against
the fake autopilot over loopback on non-default ports, directly and through a companion's
control socket. (Against the stand-in: tests/companion/test_cli_sim.py.)"""

from __future__ import annotations

import pytest

from companion.cli import main
from companion.cli_commands.outcomes import (
    EXIT_LINK,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_TIMEOUT,
    EXIT_USAGE,
)
from companion.link.mavlink_link import CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE

try:
    from tests.companion.fake_autopilot import CompanionThread, FakeAutopilot, Script, free_udp_port
except ImportError:  # pragma: no cover
    from fake_autopilot import CompanionThread, FakeAutopilot, Script, free_udp_port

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


def test_never_shares_a_udp_port_another_process_has_bound(capsys):
    import socket
    port = free_udp_port()
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # as pymavlink's udpin binds
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    holder.bind(("127.0.0.1", port))
    try:
        assert main(["status", "--connect", f"udpin:127.0.0.1:{port}"]) == EXIT_LINK
    finally:
        holder.close()
    assert "already in use by another process" in capsys.readouterr().err


def test_status_json_and_forced_disarm(capsys):
    import json
    fake, url = _fake()
    with fake:
        assert main(["arm", "--force", "--connect", url]) == EXIT_OK
        capsys.readouterr()
        assert main(["status", "--json", "--listen", "0.3", "--connect", url]) == EXIT_OK
        out = capsys.readouterr().out
        snap = json.loads(out[out.index("{"):])
        assert snap["companion"] is None
        assert snap["link"]["heartbeat"]["armed"] is True
        assert snap["link"]["autopilot"]["dialect"] == "px4"
        assert main(["disarm", "--force", "--connect", url]) == EXIT_OK
        kill = [m for m in fake.commands if m.command == CMD_COMPONENT_ARM_DISARM][-1]
        assert (kill.param1, kill.param2) == (0.0, 21196.0)
