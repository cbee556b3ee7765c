"""Setting the autopilot up once it is heard: its version (in the flight log's header), the
streams the service reads, the parameters the dialect needs (ArduPilot GUID_OPTIONS,
ATC_ANGLE_BOOST; the hover parameter when configured), then the pacer's lockstep join."""

from __future__ import annotations

import asyncio
from typing import Any

from companion.dialect import Dialect
from companion.link.port import AutopilotPort, AutopilotVersion
from companion.link.protocol import LinkError
from companion.service.context import ServiceContext
from companion.service.events import EventReporter

STILL_READING = "still reading the autopilot's parameters"


def autopilot_version_info(version: AutopilotVersion | None) -> dict[str, Any]:
    """What the flight log keeps of an AUTOPILOT_VERSION answer (None: it timed out).

    flight_sw_version packs major, minor, patch and the release type into its four bytes
    (PX4 and ArduPilot alike); flight_custom_version is the first 8 bytes of the git hash.
    """
    if version is None:
        return {"flight_sw_version": None, "version_status": "AUTOPILOT_VERSION not answered"}
    sw = version.flight_sw_version
    release = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}.get(
        sw & 0xFF, f"type {sw & 0xFF}")
    custom = version.flight_custom_version
    return {
        "flight_sw_version": sw,
        "flight_sw_version_text": f"{sw >> 24 & 0xFF}.{sw >> 16 & 0xFF}.{sw >> 8 & 0xFF} {release}",
        "flight_custom_version": custom.hex() or None,
        "board_version": version.board_version,
        "capabilities": version.capabilities,
        "version_status": "answered",
    }


class AutopilotSetup:
    def __init__(self, ctx: ServiceContext, event: EventReporter) -> None:
        self._ctx = ctx
        self._event = event
        self.engage_blocker: str | None = None
        # ArduPilot with GUID_OPTIONS bit 3 clear reads `thrust` as a climb rate (0.5 = hold).
        self.thrust_is_climb_rate = False
        self.done = False
        self.info: dict[str, Any] = {}
        self._header_has_autopilot = False

    def blocker(self) -> str | None:
        """Why engaging is refused now (None: nothing in the autopilot's set-up)."""
        if (self.engage_blocker is None and not self.done
                and self._ctx.dialect() == Dialect.ARDUPILOT):
            return STILL_READING
        return self.engage_blocker

    def _link(self) -> AutopilotPort:
        assert self._ctx.link is not None
        return self._ctx.link

    async def run(self) -> None:
        ctx = self._ctx
        link = self._link()
        while link.identity is None:
            await asyncio.sleep(0.05)
        ident = link.identity
        info: dict[str, Any] = {"system_id": ident.system_id, "component_id": ident.component_id,
                                "dialect": ident.dialect, "mav_type": ident.mav_type}
        try:
            version = await link.request_autopilot_version(timeout_s=2.0)
            info.update(autopilot_version_info(version))
            if version is not None and not version.supports_set_attitude_target:
                self.engage_blocker = ("the autopilot does not report SET_ATTITUDE_TARGET "
                                       "support (AUTOPILOT_VERSION capabilities)")
            self._log_in_header(info)
            await self._request_streams(link, info)
            if ident.dialect == Dialect.ARDUPILOT:
                await self.check_ardupilot()
            if ctx.svc.hover_thrust_source == "autopilot":
                await self._read_hover_param(ident.dialect)
        except LinkError as exc:
            self._event(f"autopilot setup incomplete: {exc}")
        self._log_in_header(info)
        await ctx.pacer.join(link, self._event)
        self.info = info
        self.done = True
        if ctx.flight_log is not None:
            ctx.flight_log.write("autopilot", {"t": ctx.clock.now(), **info})

    async def _request_streams(self, link: AutopilotPort, info: dict[str, Any]) -> None:
        svc = self._ctx.svc
        streams = {
            "ATTITUDE_QUATERNION": svc.attitude_rate_hz,
            "HIGHRES_IMU": svc.imu_rate_hz,
            "EXTENDED_SYS_STATE": 5.0,
            # 25 Hz: the runtime envelope's climb rate is at most 40 ms old (0.12 m of a
            # flight-away's 3 m/s climb; docs/SAFETY.md 12)
            "LOCAL_POSITION_NED": 25.0,
        }
        if self._ctx.lockstep:
            # A lockstep stand-in waiting for its peers answers at frozen time 0: set
            # everything up there, then join, so the run is the same every time.
            for name, hz in streams.items():
                res = await link.set_message_interval(name, hz, retries=2)
                if not res.accepted:
                    self._event(f"stream {name} at {hz:g} Hz: {res.result_name}", severity=4)
            return
        # Request each stream, then measure what arrives (docs/WIRE.md §4.1 step 6).
        checks = await link.configure_streams(streams, measure_s=svc.stream_check_s)
        for check in checks:
            info.setdefault("streams_hz", {})[check.name] = round(check.measured_hz, 1)
            if not check.ok:
                self._event(f"stream {check.name}: asked {check.requested_hz:g} Hz, "
                            f"got {check.measured_hz:.1f} Hz (result {check.result})",
                            severity=4)

    def _log_in_header(self, info: dict[str, Any]) -> None:
        """The flight log's header carries the first autopilot identified."""
        log = self._ctx.flight_log
        if log is None or self._header_has_autopilot:
            return
        self._header_has_autopilot = log.set_autopilot(dict(info))

    async def check_ardupilot(self) -> None:
        """GUID_OPTIONS and ATC_ANGLE_BOOST as the companion needs them, else a blocker."""
        link = self._link()
        blockers = []
        try:
            opts = int((await link.param_get("GUID_OPTIONS")).value)
            self.thrust_is_climb_rate = not opts & 8
            if not opts & 8:
                blockers.append(f"GUID_OPTIONS bit 3 is not set (value {opts}): the thrust "
                                "field would be a climb rate; set GUID_OPTIONS to include 8")
        except LinkError as exc:
            blockers.append(f"could not read GUID_OPTIONS ({exc})")
        try:
            boost = float((await link.param_get("ATC_ANGLE_BOOST")).value)
            if boost != 0 and not self._ctx.svc.ardupilot_compensate_angle_boost:
                blockers.append("ATC_ANGLE_BOOST is on: set it to 0, or set "
                                "service.ardupilot_compensate_angle_boost = true")
        except LinkError as exc:
            blockers.append(f"could not read ATC_ANGLE_BOOST ({exc})")
        self.engage_blocker = "; ".join(blockers) if blockers else self.engage_blocker
        if blockers:
            self._event("engaging refused until fixed: " + self.engage_blocker)

    async def recheck_before_engage(self) -> None:
        """The pilot may have fixed GUID_OPTIONS / ATC_ANGLE_BOOST since start-up: re-read."""
        if self._ctx.dialect() == Dialect.ARDUPILOT and self.done and self.engage_blocker:
            self.engage_blocker = None
            await self.check_ardupilot()

    async def _read_hover_param(self, dialect: Dialect) -> None:
        name = "MPC_THR_HOVER" if dialect == Dialect.PX4 else "MOT_THST_HOVER"
        try:
            value = float((await self._link().param_get(name)).value)
        except LinkError as exc:
            self._event(f"could not read {name} ({exc}); using the configured hover thrust")
            return
        if 0.05 < value < 0.95:
            self._ctx.control.set_hover_thrust(value)
            self._event(f"hover thrust {value:.3f} from {name}")
        else:
            self._event(f"{name} = {value} is implausible; using the configured hover thrust")
