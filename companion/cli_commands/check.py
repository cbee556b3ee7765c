"""`ibvs check`: the pre-flight check. Link, streams and their rates, the autopilot parameters
the companion depends on, the camera, its calibration, the blobs and the margin of each
target's colour range to what surrounds it; prints what is wrong in words a pilot
understands (the judging rules are in companion/preflight.py).

With a companion running (and no --connect) the link part goes through its control socket:
its measured stream rates and parameter reads. The camera part always opens the camera
itself, so stop the companion first on a device camera that only one process can open.

Exit codes: 0 every check passed (warnings allowed), 3 a check failed (unsafe or broken),
5 no autopilot link, 2 bad usage / config.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from dataclasses import dataclass
from typing import Any

from companion import preflight
from companion.cli_commands._common import (
    add_link_arguments,
    companion_running,
    direct_link_allowed,
    err,
    port_taken_message,
    run_async,
    say,
)
from companion.cli_commands.outcomes import EXIT_LINK, EXIT_OK, EXIT_REFUSED, EXIT_USAGE
from companion.config import CONFIG_DIR
from companion.dialect import Dialect
from companion.link.protocol import LANDED_STATE_NAMES
from companion.preflight import Finding, StreamSample

DEFAULT_CONFIG = CONFIG_DIR / "companion_default.toml"
MAV_LANDED_STATE_ON_GROUND = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help=f"companion config (default {DEFAULT_CONFIG.name})")
    parser.add_argument("--camera", default=None,
                        help="camera source to test instead of service.camera_source")
    parser.add_argument("--no-camera", action="store_true",
                        help="skip the camera, calibration and blob checks")
    parser.add_argument("--no-link", action="store_true",
                        help="skip the autopilot link, stream and parameter checks")
    parser.add_argument("--frames", type=int, default=10,
                        help="camera frames to grab for the camera and blob checks (10)")
    parser.add_argument("--measure", type=float, default=1.5, metavar="S",
                        help="how long to measure the stream rates (1.5 s)")
    add_link_arguments(parser)


def _load_config(path: str | None):
    from companion.config import ConfigError
    from companion.service.config import load_companion_config
    try:
        return load_companion_config(path or DEFAULT_CONFIG), None
    except ConfigError as exc:
        return None, str(exc)
    except OSError as exc:
        return None, f"cannot read the config: {exc}"


def required_streams(cfg: Any) -> dict[str, float]:
    """The streams the companion requests (as companion.service does), at its config's rates."""
    svc = cfg.service
    return {"ATTITUDE_QUATERNION": float(svc.attitude_rate_hz),
            "HIGHRES_IMU": float(svc.imu_rate_hz), "EXTENDED_SYS_STATE": 5.0}


# ------------------------------------------------------------------------------- link


@dataclass
class LinkPart:
    """What the link checks found, and whether the autopilot reports the vehicle landed."""

    findings: list[Finding]
    code: int
    on_ground: bool = False


async def _link_checks_direct(args: argparse.Namespace, cfg: Any) -> LinkPart:
    from companion.link.mavlink_link import LinkError, MavlinkLink, ParamTimeout
    from companion.link.urls import ConnectionUrlError
    url = args.connect or cfg.service.link_url
    try:
        link = MavlinkLink(url, baud=args.baud or cfg.service.baud,
                           autopilot_system=args.sysid)
    except ConnectionUrlError as exc:
        return LinkPart([Finding("link", "fail", f"bad connection string: {exc}")], EXIT_USAGE)
    taken = port_taken_message(link.parsed)
    if taken:
        return LinkPart([Finding("link", "fail", taken)], EXIT_LINK)
    try:
        await link.open()
        ident = await link.wait_autopilot(args.wait, progress=err)
        hb = link.heartbeat
        findings = preflight.check_heartbeat(
            ident.dialect, ident.system_id, hb.mode_label if hb else None,
            hb.armed if hb else None, hb.system_status_name if hb else None,
            link.heartbeat_age_s())
        findings += _system_id_findings(args, ident.dialect, ident.system_id, cfg)
        wanted = required_streams(cfg)
        checks = await link.configure_streams(wanted, measure_s=args.measure)
        findings += preflight.check_streams([
            StreamSample(c.name, c.requested_hz, c.measured_hz,
                         None if c.result is None else c.result == 0) for c in checks])
        values: dict[str, Any] = {}
        for name in preflight.params_for(ident.dialect):
            try:
                values[name] = (await link.param_get(name)).value
            except ParamTimeout:
                values[name] = None
        findings += _param_findings(ident.dialect, values, cfg,
                                    position=link.rate_hz("LOCAL_POSITION_NED") > 0)
        findings += preflight.check_link_quality(link.counters.as_dict())
        return LinkPart(findings, EXIT_OK, link.landed_state() == MAV_LANDED_STATE_ON_GROUND)
    except LinkError as exc:
        return LinkPart([Finding("link", "fail", str(exc),
                                 "check the connection string, cable and baud rate")], EXIT_LINK)
    finally:
        await link.close()


async def _link_checks_companion(args: argparse.Namespace, cfg: Any) -> LinkPart:
    from companion.client import CompanionClient, CompanionError
    try:
        async with CompanionClient(args.socket) as companion:
            snap = await companion.link_status()
            ap = snap.get("autopilot")
            hb = snap.get("heartbeat") or {}
            if ap is None:
                return LinkPart(preflight.check_heartbeat(None, None, None, None, None,
                                                          float("inf")), EXIT_LINK)
            findings = [Finding("link", "ok", "checked through the running companion")]
            dialect = Dialect(ap["dialect"])
            findings += preflight.check_heartbeat(
                dialect, ap["system_id"], hb.get("mode_label"), hb.get("armed"),
                hb.get("system_status"), float(hb.get("age_s", float("inf"))))
            findings += _system_id_findings(args, dialect, int(ap["system_id"]), cfg)
            rates = snap.get("rates_hz") or {}
            findings += preflight.check_streams([
                StreamSample(name, hz, float(rates.get(name, 0.0)))
                for name, hz in required_streams(cfg).items()])
            values: dict[str, Any] = {}
            for name in preflight.params_for(dialect):
                try:
                    values[name] = await companion.param_value(name)
                except CompanionError:
                    values[name] = None
            findings += _param_findings(dialect, values, cfg,
                                        position=float(rates.get("LOCAL_POSITION_NED", 0)) > 0)
            findings += preflight.check_link_quality(snap.get("counters") or {})
            return LinkPart(findings, EXIT_OK,
                            snap.get("landed_state") == LANDED_STATE_NAMES[
                                MAV_LANDED_STATE_ON_GROUND])
    except CompanionError as exc:
        return LinkPart([Finding("link", "fail", f"the companion did not answer: {exc}")],
                        EXIT_LINK)


def _system_id_findings(args: argparse.Namespace, dialect: Dialect, found: int,
                        cfg: Any) -> list[Finding]:
    """--sysid pins the id on the command line; else the config's."""
    return preflight.check_system_id(dialect, found,
                                     args.sysid or int(cfg.service.autopilot_system_id))


def _param_findings(dialect: Dialect, values: dict[str, Any], cfg: Any,
                    position: bool) -> list[Finding]:
    # flying with the autopilot's hover value, there is no second one to compare it with
    from_autopilot = cfg.service.hover_thrust_source == "autopilot"
    return preflight.check_params(
        dialect, values,
        config_hover=None if from_autopilot else float(cfg.vehicle.hover_thrust),
        position_available=position,
        compensate_angle_boost=bool(cfg.service.ardupilot_compensate_angle_boost))


# ----------------------------------------------------------------------------- camera


def camera_checks(cfg: Any, config_path: str | None, source: str, frames_wanted: int,
                  on_ground: bool = False) -> list[Finding]:
    """Calibration, then camera frames, then blobs (each only if the previous one worked);
    `on_ground`: the autopilot reports the vehicle landed."""
    findings: list[Finding] = []
    camera = cfg.camera
    try:
        from companion.core.camera_model import CameraModel
        from companion.io.calibration import resolve_camera
        camera = resolve_camera(cfg.camera, config_path or DEFAULT_CONFIG)
        CameraModel.from_config(camera)
        desc = (f"{camera.model} {camera.width_px}x{camera.height_px}, "
                f"fx {camera.fx_px:.1f} px"
                + (f", from {camera.calibration_file}" if camera.calibration_file else ""))
        findings += preflight.check_calibration(None, desc)
    except ImportError as exc:
        findings += preflight.check_calibration(f"calibration support missing ({exc})", "")
        return findings
    except Exception as exc:  # CalibrationError / CameraModelError carry pilot words
        findings += preflight.check_calibration(str(exc), "")
        return findings

    try:
        from companion.io.camera_sources import CameraSourceError, open_source
    except ImportError as exc:
        return findings + [Finding("camera", "fail", f"camera support missing ({exc})")]
    expected = (camera.width_px, camera.height_px)
    images = []
    error = None
    t0 = time.monotonic()
    t_last = t0
    try:
        with open_source(source, expected_size=expected, latency_ms=camera.latency_ms,
                         connect_timeout_s=3.0) as cam:
            for _ in range(max(1, frames_wanted)):
                frame = cam.read(timeout_s=2.0)
                if not images:
                    t0 = time.monotonic()
                t_last = time.monotonic()
                images.append(frame.image)
    except CameraSourceError as exc:
        error = str(exc)
    except OSError as exc:
        error = f"{type(exc).__name__}: {exc}"
    if error is not None and images:
        error = f"{error} (after {len(images)} frames)"
    size = (int(images[-1].shape[1]), int(images[-1].shape[0])) if images else None
    findings += preflight.check_camera(source, error, len(images), t_last - t0, size, expected,
                                       camera.rate_hz)
    if images:
        findings += blob_checks(cfg, images, expected, on_ground)
        findings += colour_checks(cfg, images)
    return findings


def blob_checks(cfg: Any, images: list, size: tuple[int, int],
                on_ground: bool = False) -> list[Finding]:
    try:
        from companion.vision.tracker import BlobTracker
    except ImportError as exc:
        return [Finding("blobs", "fail", f"vision support missing ({exc})")]
    try:
        tracker = BlobTracker(cfg.targets, cfg.vision, size[0], size[1])
        best = None
        for i, image in enumerate(images):
            det = tracker.update(image, float(i))
            if best is None or det.n_found > best.n_found:
                best = det
    except Exception as exc:  # VisionError / ConfigError name what is wrong
        return [Finding("blobs", "fail", f"blob detection failed: {exc}")]
    assert best is not None
    return preflight.check_blobs(best.n_found, len(best.targets), best.required, best.summary(),
                                 on_ground)


def colour_checks(cfg: Any, images: list) -> list[Finding]:
    """The configured colour ranges' margins to the targets' own pixels, the floor and other
    blobs in these frames (companion/vision/colour_calibration.py, as calibrate-colours)."""
    try:
        import cv2

        from companion.vision.colour_calibration import ColourRange
        from companion.vision.colour_survey import (
            HUE_SCALE,
            expected_hues,
            measure,
            pool,
            survey_frame,
        )
        from companion.vision.detector import colour_specs
    except ImportError as exc:
        return [Finding("colours", "fail", f"vision support missing ({exc})")]
    try:
        specs = colour_specs(cfg.targets, cfg.vision)
    except Exception as exc:  # ConfigError names the target and key
        return [Finding("colours", "fail", f"colour ranges: {exc}")]
    rgb = cfg.vision.channel_order == "rgb"
    frames = [cv2.cvtColor(im, cv2.COLOR_RGB2BGR) if rgb else im
              for im in images if im.ndim == 3 and im.shape[2] == 3]
    if not frames:
        return [Finding("colours", "fail", "the camera gives grey frames: no colours to check")]
    names = [s.name for s in specs]
    hues = expected_hues(cfg.targets)
    pooled = pool([survey_frame(f, cfg.targets, hues, cfg.vision.acquire_area_ratio)
                   for f in frames], names)
    ranges = {s.name: ColourRange(s.hue * HUE_SCALE, s.hue_tol * HUE_SCALE,
                                  s.sat_min, s.val_min) for s in specs}
    not_located = {n: pooled.missing.get(n, "") for n in names if n not in pooled.targets}
    return preflight.check_colours(measure(pooled, ranges), not_located)


# ------------------------------------------------------------------------------- main


def run(args: argparse.Namespace) -> int:
    cfg, problem = _load_config(args.config)
    if cfg is None:
        err(f"config: {problem}")
        return EXIT_USAGE

    async def go() -> int:
        findings: list[Finding] = []
        link_code = EXIT_OK
        on_ground = False
        if not args.no_link:
            running = await companion_running(args)
            why = direct_link_allowed(args.connect) if running and args.connect else None
            if why:
                part = LinkPart([Finding("link", "fail", why)], EXIT_LINK)
            elif running and not args.connect:
                part = await _link_checks_companion(args, cfg)
            else:
                part = await _link_checks_direct(args, cfg)
            findings += part.findings
            link_code, on_ground = part.code, part.on_ground
        if not args.no_camera:
            source = args.camera or cfg.service.camera_source
            findings += await asyncio.get_running_loop().run_in_executor(
                None, camera_checks, cfg, args.config, source, args.frames, on_ground)
        for f in findings:
            say(f.line())
        if link_code != EXIT_OK:
            say("PRE-FLIGHT CHECK FAILED: no usable autopilot link")
            return link_code
        if preflight.failed(findings):
            n = sum(f.severity == "fail" for f in findings)
            say(f"PRE-FLIGHT CHECK FAILED: {n} problem(s) above must be fixed before flight")
            return EXIT_REFUSED
        warns = sum(f.severity == "warn" for f in findings)
        say("pre-flight check passed" + (f" with {warns} warning(s)" if warns else ""))
        return EXIT_OK

    return run_async(go())
