"""Who may speak on the companion's MAVLink link (docs/SAFETY.md 4-7), against the real
service on 127.0.0.1: a fake autopilot (tests/companion/test_service.py's, optionally
signing) and a hostile peer as its own process (tests/companion/hostile_peer.py) that sends
from its own sockets: spoofed ATTITUDE_QUATERNION with the autopilot's ids (unsigned, and
signed with a wrong key), a rogue early HEARTBEAT, a second bind of the port, an old-stamped
ATTITUDE, NaN values, a spoofed HEARTBEAT HOLD and 5000 datagrams from new source ports.
The engaged companion must obey none of them, keep flying and keep its step rate; what the
autopilot itself sends is checked too (NaN, stamps from another clock)."""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.link.port import AttitudeSample
from companion.service import state_machine as sm
from companion.service.service import CompanionService, ServiceError
from tests.companion.test_service import Harness, make_config

pytestmark = pytest.mark.timeout(90)

HOSTILE = Path(__file__).with_name("hostile_peer.py")
KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))


def harness(tmp_path: Path, **kwargs) -> Harness:
    """The service and its fake autopilot; the attitude may be up to 1 s old (the envelope's
    limit) before a failsafe, so a loaded test machine does not end the flight early: these
    tests are about strangers, not timing."""
    return Harness(tmp_path, **{"attitude_timeout_s": 1.0, **kwargs})


def signing_overrides(tmp_path: Path) -> dict:
    key_file = tmp_path / "mavlink.key"
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(KEY)
    return {"signing_key_file": str(key_file),
            "signing_state_file": str(tmp_path / "signing-state.json")}


async def hostile(port: int, mode: str, *args: str, timeout_s: float = 60.0) -> dict:
    """Run the hostile peer to its end (bounded); its JSON report."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, str(HOSTILE), str(port), mode, *args,
        stdout=asyncio.subprocess.PIPE, env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        out, _ = await asyncio.wait_for(proc.communicate(), timeout_s)
    except asyncio.TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    assert proc.returncode == 0
    return json.loads(out.decode().strip().splitlines()[-1])


def record_attitude(h: Harness) -> list[AttitudeSample]:
    seen: list[AttitudeSample] = []
    h.service.ctx.link.on_attitude(seen.append)
    return seen


def level(samples: list[AttitudeSample]) -> bool:
    return all(np.allclose(s.q_wxyz, [1, 0, 0, 0], atol=1e-6) for s in samples)


def setpoints_in_envelope(h: Harness, since: float) -> bool:
    limits = h.cfg.limits
    for t, _, q, thrust in h.ap.setpoints:
        if t < since:
            continue
        tilt = math.degrees(2 * math.acos(min(1.0, math.sqrt(q[0] ** 2 + q[3] ** 2))))
        if not (math.isfinite(thrust) and 0 <= thrust <= limits.max_thrust + 1e-6
                and tilt <= limits.max_tilt_deg + 1e-3):
            return False
    return True


async def clock_offset(h: Harness) -> float:
    """The companion's estimate of the autopilot's clock, seeded by the autopilot's own
    ATTITUDE (the fake streams ATTITUDE_QUATERNION only)."""
    for _ in range(3):
        h.ap.conn.mav.attitude_send(h.ap.boot_ms(), 0.0, 0.0, 0.0, 0, 0, 0)
        await asyncio.sleep(0.05)
    estimate = h.service.ctx.link.autopilot_clock.estimate()
    assert estimate is not None
    return estimate.offset_s


async def engaged(h: Harness) -> float:
    assert (await h.engage()).accepted
    assert h.service.machine.state == sm.State.ENGAGED
    return time.monotonic()


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "wrong-key"])
async def test_spoofed_attitude_with_the_autopilots_ids_is_not_obeyed(tmp_path, signed):
    overrides = signing_overrides(tmp_path) if signed else {}
    async with harness(tmp_path, key=KEY if signed else None, **overrides) as h:
        start = await engaged(h)
        seen = record_attitude(h)
        args = ["--key-hex", WRONG_KEY.hex()] if signed else []
        report = await hostile(h.port, "attq", "--seconds", "1.5", *args)
        assert report["sent"] > 100 and report["received"] == 0  # nothing sent to it
        counters = h.service.ctx.link.counters
        if signed:
            assert counters.bad_signature >= report["sent"] * 0.9
        else:
            assert counters.foreign_autopilot_ids >= report["sent"] * 0.9
        assert len(seen) > 50 and level(seen)  # only the autopilot's level attitude
        assert h.service.machine.state == sm.State.ENGAGED
        assert setpoints_in_envelope(h, start)
        status = h.service.ctx.link.snapshot()
        assert (status["signing"] is not None) == signed
        if signed:
            assert status["signing"]["required"] and status["signing"]["good"] > 0


async def test_spoofed_heartbeat_hold_does_not_disengage(tmp_path):
    async with harness(tmp_path) as h:
        await engaged(h)
        report = await hostile(h.port, "hold", "--seconds", "1.0", "--rate-hz", "50")
        assert report["sent"] > 20
        assert h.service.machine.state == sm.State.ENGAGED
        assert h.service.ctx.link.heartbeat.mode_name == "offboard"
        assert h.service.ctx.link.counters.foreign_autopilot_ids >= report["sent"] * 0.9


@pytest.mark.parametrize("mode", ["old-attitude", "nan"])
async def test_a_strangers_old_stamp_or_nan_changes_nothing(tmp_path, mode):
    async with harness(tmp_path) as h:
        await engaged(h)
        link = h.service.ctx.link
        offset = await clock_offset(h)
        await hostile(h.port, mode, "--seconds", "1.0", "--rate-hz", "50")
        assert h.service.machine.state == sm.State.ENGAGED
        assert link.counters.reboots == 0
        assert abs(link.autopilot_clock.estimate().offset_s - offset) < 0.05


async def test_the_autopilots_own_nan_and_old_stamps_are_refused_and_counted(tmp_path):
    h = harness(tmp_path)
    h.ap.t0 -= 100.0  # booted 100 s ago: a stamp of 5 ms is far behind its clock
    async with h:
        start = await engaged(h)
        link = h.service.ctx.link
        offset = await clock_offset(h)
        seen = record_attitude(h)
        mav = h.ap.conn.mav  # from the autopilot's own address and ids
        for _ in range(3):
            mav.attitude_quaternion_send(h.ap.boot_ms(), *[math.nan] * 4, 0, 0, 0)
            mav.attitude_send(h.ap.boot_ms(), math.nan, 0, 0, 0, 0, 0)
            mav.attitude_send(5, 0.5, 0.5, 0, 0, 0, 0)  # another clock: not a reboot alone
            mav.attitude_send(h.ap.boot_ms() + 60_000, 0.0, 0.0, 0.0, 0, 0, 0)  # the future
            await asyncio.sleep(0.3)
        await asyncio.sleep(0.3)
        c = link.counters
        assert c.invalid_values >= 6 and c.stamps_behind >= 1 and c.stamps_ahead >= 1
        assert c.reboots == 0
        assert abs(link.autopilot_clock.estimate().offset_s - offset) < 0.05
        assert all(np.all(np.isfinite(s.q_wxyz)) for s in seen)
        assert all(abs(s.q_wxyz[1]) < 1e-6 for s in seen)  # never the old stamp's roll
        assert h.service.machine.state == sm.State.ENGAGED
        assert setpoints_in_envelope(h, start)


@pytest.mark.parametrize("signed", [False, True], ids=["other-ids", "same-ids-unsigned"])
async def test_a_rogue_early_heartbeat_is_never_adopted(tmp_path, signed):
    """The rogue talks first: as another autopilot (7/1) on an unsigned link, or with the
    autopilot's own ids 1/1 but unsigned on a signed link."""
    overrides = signing_overrides(tmp_path) if signed else {}
    h = harness(tmp_path, key=KEY if signed else None, **overrides)
    rogue = asyncio.create_task(hostile(h.port, "rogue-heartbeat", "--seconds", "6",
                                        "--rate-hz", "20", "--sysid", "1" if signed else "7"))
    await asyncio.sleep(1.0)  # the rogue's heartbeats queue up on the port first
    async with h:
        link = h.service.ctx.link
        ident = link.identity
        assert (ident.system_id, ident.component_id) == (1, 1)
        await asyncio.sleep(0.5)
        assert link.heartbeat.mode_name == "hold"  # the fake's, not the rogue's
        if signed:
            assert link.counters.bad_signature > 0
        else:
            assert link.counters.other_autopilots > 0
        report = await rogue
        assert report["received"] == 0  # the companion never answered the rogue


async def test_a_second_bind_of_the_port_fails_and_a_taken_port_is_a_clear_error(tmp_path):
    async with harness(tmp_path) as h:
        report = await hostile(h.port, "bind")
        assert report == {"bound": False, "error": "Address already in use"}
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", 0))
    port = squatter.getsockname()[1]
    try:
        service = CompanionService(make_config(tmp_path, port), frame_source=None,
                                   control_socket=False)
        with pytest.raises(ServiceError, match=f"UDP port 127.0.0.1:{port} is already taken"):
            await service.start()
    finally:
        squatter.close()


async def test_a_flood_from_new_source_ports_keeps_the_step_rate(tmp_path):
    async with harness(tmp_path) as h:
        await engaged(h)

        def rate(since: float, until: float) -> float:
            return sum(1 for t, *_ in h.ap.setpoints if since <= t < until) / (until - since)

        t0 = time.monotonic()
        await asyncio.sleep(1.0)
        before = rate(t0, time.monotonic())
        report = await hostile(h.port, "flood", "--count", "5000", "--seconds", "30")
        # "for good": the rate once the flood is over (while it lasts, the flooding process
        # competes for the same two cores, which says nothing about the companion)
        t1 = time.monotonic()
        await asyncio.sleep(1.0)
        after = rate(t1, time.monotonic())
        assert report["sent"] == 5000 and report["received"] == 0
        assert after >= 0.8 * before, (before, after)
        assert h.service.machine.state == sm.State.ENGAGED
        assert h.service.ctx.link.counters.foreign_autopilot_ids >= 4500
