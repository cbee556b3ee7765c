"""The link's signing parts and its stamp rules, without sockets: keys (owner-only files,
MAVProxy's passphrase), timestamps that survive a restart, replays refused, a forged frame
that cannot block the real stream, and a reboot believed only on consistent evidence."""

from __future__ import annotations

import hashlib
import os

import pytest

from companion.link.protocol import mavlink
from companion.link.signing import (
    LinkSigning,
    SigningError,
    SigningSettings,
    key_from_passphrase,
    load_key_file,
    settings_from,
)
from companion.link.stamps import Stamp, StampCheck

KEY = bytes(range(32))


def key_file(tmp_path, mode: int = 0o600, data: bytes = KEY):
    path = tmp_path / "k.key"
    path.write_bytes(data)
    os.chmod(path, mode)
    return path


def test_passphrase_is_mavproxys_sha256():
    assert key_from_passphrase("swordfish") == hashlib.sha256(b"swordfish").digest()


def test_key_file_must_be_owner_only_and_32_bytes(tmp_path):
    assert load_key_file(key_file(tmp_path)) == KEY
    with pytest.raises(SigningError, match="readable or writable by others.*chmod 600"):
        load_key_file(key_file(tmp_path, 0o644))
    with pytest.raises(SigningError, match="expected 32 bytes"):
        load_key_file(key_file(tmp_path, data=b"short"))
    assert load_key_file(key_file(tmp_path, data=KEY.hex().encode() + b"\n")) == KEY
    with pytest.raises(SigningError, match="not both"):
        settings_from(str(key_file(tmp_path)), "x", None, "")
    assert settings_from("", "x", None, "").required  # required by default with a key


def signed_frames(state, n: int, key: bytes = KEY, timestamp: int | None = None):
    sender = LinkSigning(SigningSettings(key, state_path=state))
    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    sender.sign_with(packer)
    if timestamp is not None:
        packer.signing.timestamp = timestamp
    frames = [mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(packer)
              for _ in range(n)]
    return sender, packer, frames


def receiver(state, required: bool = True):
    signing = LinkSigning(SigningSettings(KEY, required=required, state_path=state))
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    signing.check_with(parser)
    return signing, parser


def accepted(parser, frame: bytes) -> bool:
    msgs = parser.parse_buffer(frame) or []
    return any(m.get_type() == "HEARTBEAT" for m in msgs)


def test_outgoing_timestamps_never_go_back_across_restarts(tmp_path):
    state = tmp_path / "state.json"
    far_ahead = 10 ** 12  # a clock that was once ahead (or stepped back since)
    sender, packer, _ = signed_frames(state, 3, timestamp=far_ahead)
    sender.save(0.0, force=True)
    assert oct(state.stat().st_mode & 0o777) == "0o600"
    _, restarted, _ = signed_frames(state, 0)
    assert restarted.signing.timestamp > packer.signing.timestamp


def test_replays_are_refused_before_and_after_a_restart(tmp_path):
    state = tmp_path / "rx-state.json"
    _, _, frames = signed_frames(tmp_path / "tx.json", 2)
    signing, parser = receiver(state)
    assert accepted(parser, frames[0]) and accepted(parser, frames[1])
    assert not accepted(parser, frames[0])  # replayed: not newer than the last
    signing.save(0.0, force=True)
    _, parser2 = receiver(state)
    assert not accepted(parser2, frames[1])  # replayed after our restart
    assert not accepted(parser2, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(
        mavlink.MAVLink(None, srcSystem=1, srcComponent=1)))  # unsigned: refused


def test_a_forged_frame_far_ahead_does_not_block_the_real_stream(tmp_path):
    _, _, real = signed_frames(tmp_path / "a.json", 2)
    _, _, forged = signed_frames(tmp_path / "b.json", 1, key=bytes(32), timestamp=2 ** 46)
    _, parser = receiver(tmp_path / "rx.json")
    assert accepted(parser, real[0])
    assert not accepted(parser, forged[0])
    assert accepted(parser, real[1])


def test_the_allow_list_passes_unsigned_radio_status_only():
    sg_parser = mavlink.MAVLink(None)
    LinkSigning(SigningSettings(KEY, state_path=None)).check_with(sg_parser)
    plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    radio = mavlink.MAVLink_radio_status_message(1, 2, 3, 4, 5, 6, 7).pack(plain)
    assert [m.get_type() for m in sg_parser.parse_buffer(radio)] == ["RADIO_STATUS"]


def test_one_old_stamp_is_never_a_reboot_but_a_consistent_new_clock_is():
    check = StampCheck()
    t = 0.0
    for _ in range(100):
        t += 0.01
        assert check.stamped(100.0 + t, t) is Stamp.ACCEPT
    assert check.stamped(0.005, t) is Stamp.OTHER_CLOCK  # one old message
    assert check.stamped(1000.0, t) is Stamp.FUTURE
    assert not check.heartbeat(t)
    for _ in range(5):  # old stamps that do not advance with time: not one clock
        t += 0.6
        assert check.stamped(0.005, t) is Stamp.OTHER_CLOCK
        assert not check.heartbeat(t)
    verdicts = []
    for i in range(4):  # a rebooted autopilot: its stamps advance with ours, a HEARTBEAT
        t += 0.05
        verdicts.append(check.stamped(2.0 + 0.05 * i, t))
        if i == 1:
            assert not check.heartbeat(t)
    assert verdicts[:2] == [Stamp.OTHER_CLOCK] * 2 and Stamp.REBOOT in verdicts
    assert check.stamped(2.0 + 0.05 * 4 + 0.01, t + 0.06) is Stamp.ACCEPT
