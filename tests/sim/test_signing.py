"""MAVLink 2 signing against the stand-in (docs/WIRE.md 5.3, docs/SAFETY.md 5): `ibvs signing
setup` keys it over the link it is given; once keyed it takes a new key only from a
SETUP_SIGNING signed with the current one, never from a stranger's unsigned one; MAVProxy
with the passphrase arms a stand-in that requires signatures, and without it cannot."""

from __future__ import annotations

import hashlib
import time

import pytest
from standin_harness import RunningSim, connect
from test_mavproxy import SPEED, Console, _mavproxy

from companion.cli import main
from companion.cli_commands.outcomes import EXIT_LINK, EXIT_OK

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def sha(passphrase: str) -> bytes:
    return hashlib.sha256(passphrase.encode()).digest()


def setup(rs: RunningSim, tmp_path, *args: str) -> int:
    return main(["signing", "setup", "--connect", f"udpin:127.0.0.1:{rs.api_port}",
                 "--wait", "5", "--state-file", str(tmp_path / "state.json"), *args])


def test_signing_setup_keys_the_standin_and_only_the_current_key_rekeys_it(tmp_path):
    with RunningSim("px4") as rs:  # MAV_SIGN_CFG 0: unsigned traffic still accepted
        assert setup(rs, tmp_path, "--passphrase", "one") == EXIT_OK
        assert rs.sim.signing_key == sha("one")
        # A stranger's unsigned SETUP_SIGNING (MAVProxy's `signing setup` without the key)
        stranger = connect(rs.gcs_port)
        assert stranger.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        stranger.mav.setup_signing_send(1, 1, list(sha("evil")), 0)
        time.sleep(0.5)
        assert rs.sim.signing_key == sha("one")
        assert rs.sim.summary(1.0).counters.get("setup_signing_refused_unsigned", 0) >= 1
        stranger.close()
        # Without the current key the command's SETUP_SIGNING is refused, and it says so
        assert setup(rs, tmp_path, "--passphrase", "two") == EXIT_LINK
        assert rs.sim.signing_key == sha("one")
        assert setup(rs, tmp_path, "--passphrase", "two",
                     "--current-passphrase", "one") == EXIT_OK
        assert rs.sim.signing_key == sha("two")


def test_mavproxy_arms_a_signed_standin_only_with_the_passphrase():
    exe = _mavproxy()
    with RunningSim("px4", speed=SPEED, signing={"passphrase": "swordfish"},
                    autopilot={"params": {"MAV_SIGN_CFG": 1}}) as rs:
        console = Console(exe, rs.gcs_port)
        try:
            console.expect("online system 1", 15)
            console.send("long DO_SET_MODE 1 4 3")
            console.send("arm throttle")
            time.sleep(3.0)
            assert not rs.sim.ap.armed  # unsigned commands are dropped
            console.send("signing key swordfish")
            console.send("long DO_SET_MODE 1 4 3")
            console.expect("DO_SET_MODE: ACCEPTED")
            console.send("arm throttle")
            console.expect("COMPONENT_ARM_DISARM: ACCEPTED")
            assert rs.sim.ap.armed
        finally:
            console.close()
