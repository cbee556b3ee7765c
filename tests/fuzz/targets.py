"""Fuzz targets: every parser and entry point an outsider's bytes reach, each a function of one
byte string that returns normally or raises only the error the entry point documents.

Each target is run by atheris (coverage-guided, `tests/fuzz/run.py`, `make fuzz`) and by
hypothesis where atheris is not installed. A crash is any other exception, a hang (the
driver's per-input timeout) or an allocation over the driver's memory limit; each one found
becomes a regression test in tests/fuzz/test_regressions.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import math
import os
import struct
import tempfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from companion.config import CONFIG_DIR, ConfigError, TargetsConfig, read_toml, validate
from companion.io import frame_protocol as fp
from companion.io.calibration import load_calibration
from companion.link.control_socket import ControlServer
from companion.service.config import load_companion_config
from companion.vision.config import VisionConfig
from companion.vision.detector import VisionError
from companion.vision.tracker import BlobTracker

CAMERA_SIZE = (160, 120)  # small frames: many executions per second, same code paths
_SCRATCH = Path(tempfile.mkdtemp(prefix="ibvs-fuzz-"))


class _Bytes:
    """Draws typed values from the front of a byte string (an atheris-free data provider)."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def take(self, n: int) -> bytes:
        out = self.data[self.pos:self.pos + n]
        self.pos += len(out)
        return out

    def uint(self, n: int = 1) -> int:
        return int.from_bytes(self.take(n).ljust(n, b"\0"), "little")

    def rest(self) -> bytes:
        return self.take(len(self.data))


# --------------------------------------------------------------------- frame stream bytes


def frame_stream(data: bytes) -> None:
    """Raw bytes from the camera's TCP stream into the decoder, split at fuzzed points: it
    never raises (non-strict), and whatever it yields is a well-formed frame no larger than
    the configured camera."""
    src = _Bytes(data)
    cuts = [src.uint(2) for _ in range(3)]
    body = src.rest()
    dec = fp.FrameDecoder(max_size=CAMERA_SIZE)
    frames = []
    last = 0
    for cut in sorted(c % (len(body) + 1) for c in cuts) + [len(body)]:
        frames += dec.feed(body[last:cut])
        last = cut
    for f in frames:
        if f.is_tick:
            assert f.image.size == 0
        else:
            assert f.width <= CAMERA_SIZE[0] and f.height <= CAMERA_SIZE[1]
            assert f.image.dtype == np.uint8
    assert dec.buffered <= len(body)
    strict = fp.FrameDecoder(strict=True, max_size=CAMERA_SIZE)
    with contextlib.suppress(fp.FrameProtocolError):
        strict.feed(body)


def _framed(data: bytes) -> bytes:
    """A valid header in front of fuzzed bytes, so the fuzzer starts inside a frame."""
    src = _Bytes(data)
    w, h = 1 + src.uint() % CAMERA_SIZE[0], 1 + src.uint() % CAMERA_SIZE[1]
    return fp.pack_header(src.uint(4), src.uint(4), w, h, fp.PIXEL_BGR8) + src.rest()


def frame_stream_in_frame(data: bytes) -> None:
    frame_stream(b"\0\0\0\0\0\0" + _framed(data))


def _jpeg_of(width: int, height: int) -> bytes:
    from sim.camera.frame_encoder import encode_jpeg

    return encode_jpeg(np.full((height, width, 3), (40, 90, 200), np.uint8), 80)


def frame_stream_jpeg(data: bytes) -> None:
    """A JPEG record whose payload is fuzzed (a real JPEG, overwritten in part): it comes
    out as the announced image or is dropped and counted as undecodable, the next record
    still decodes, and nothing raises."""
    src = _Bytes(data)
    w, h = 1 + src.uint() % CAMERA_SIZE[0], 1 + src.uint() % CAMERA_SIZE[1]
    jpeg = bytearray(_jpeg_of(16, 8) if src.uint() % 2 else _jpeg_of(w, h))
    at = src.uint(2) % len(jpeg)
    patch = src.rest()[:len(jpeg) - at]
    jpeg[at:at + len(patch)] = patch
    good = fp.pack_frame(9, 1, np.zeros((8, 16, 3), np.uint8))
    dec = fp.FrameDecoder(max_size=CAMERA_SIZE)
    frames = dec.feed(fp.pack_jpeg_frame(1, 0, w, h, bytes(jpeg)) + good)
    assert frames[-1].seq == 9 and dec.errors == 0
    for f in frames[:-1]:
        assert f.image.shape[:2] == (h, w) and f.image.dtype == np.uint8
    assert len(frames) - 1 + dec.decode_errors == 1


# -------------------------------------------------------------- decoded frames into vision

_DTYPES = (np.uint8, np.uint8, np.uint8, np.float32, np.float64, np.int16, np.uint16, np.bool_)
_TRACKER: BlobTracker | None = None


def _tracker() -> BlobTracker:
    global _TRACKER
    if _TRACKER is None:
        targets = validate(TargetsConfig,
                           read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
        _TRACKER = BlobTracker(targets, VisionConfig(), *CAMERA_SIZE)
    return _TRACKER


def vision_frame(data: bytes) -> None:
    """Any array a broken camera source could hand over (wrong size, type, shape; all
    black, all saturated, NaN-laden floats; random pixels), with any time stamp: the tracker
    returns detections or raises VisionError, nothing else; a state it keeps across frames
    must survive a bad one."""
    src = _Bytes(data)
    kind = src.uint() % 8
    dtype = _DTYPES[src.uint() % len(_DTYPES)]
    w, h = CAMERA_SIZE
    if src.uint() % 4 == 0:  # a wrong size or shape now and then
        shape: tuple[int, ...] = tuple(src.uint() % 200 for _ in range(1 + src.uint() % 4))
    else:
        shape = (h, w, 3)
    t_raw = src.take(8)
    t = struct.unpack("<d", t_raw.ljust(8, b"\0"))[0] if src.uint() % 2 else None
    n = int(np.prod(shape, dtype=np.int64)) if shape else 0
    if n > 4 * w * h * 3:
        shape, n = (h, w, 3), h * w * 3
    if kind == 0:
        img = np.zeros(shape, dtype)
    elif kind == 1:
        img = np.full(shape, 255, dtype) if dtype != np.bool_ else np.ones(shape, dtype)
    elif kind == 2 and np.issubdtype(dtype, np.floating):
        img = np.full(shape, np.nan, dtype)
    else:
        raw = np.frombuffer(src.rest().ljust(1, b"\0"), np.uint8)
        img = np.resize(raw, n).reshape(shape).astype(dtype, copy=False) if n else np.zeros(
            shape, dtype)
    tracker = _tracker()
    try:
        det = tracker.update(img, t)
    except VisionError:
        return
    assert len(det.targets) == len(tracker.names)
    for target in det.targets:  # a found centroid is a finite point inside the image
        if target.found:
            inside = (-0.5 <= target.x_px <= CAMERA_SIZE[0] - 0.5
                      and -0.5 <= target.y_px <= CAMERA_SIZE[1] - 0.5)
            assert inside, (target, img.shape, img.dtype, t)


# -------------------------------------------------------------------- config and calibration


def _write(name: str, data: bytes) -> Path:
    path = _SCRATCH / name
    path.write_bytes(data)
    return path


def config_file(data: bytes) -> None:
    """A companion config file's bytes: it loads, or ConfigError names what is wrong."""
    path = _write("fuzz.toml", data)
    with contextlib.suppress(ConfigError):
        load_companion_config(path)


def config_over_defaults(data: bytes) -> None:
    """Fuzzed tables over the real defaults, so the fuzzer reaches the schema checks."""
    head = f'include = ["{CONFIG_DIR / "companion_default.toml"}"]\n'.encode()
    config_file(head + data)


def calibration_file(data: bytes) -> None:
    """A calibration file (YAML/JSON via OpenCV, or TOML): loads, or CalibrationError."""
    suffix = (".yaml", ".json", ".toml", ".xml")[data[0] % 4] if data else ".yaml"
    path = _write("calib" + suffix, data[1:])
    with contextlib.suppress(ConfigError):
        load_calibration(path)


# -------------------------------------------------------------------- control socket, CLI

_SERVER: ControlServer | None = None


async def _echo(args: dict) -> dict:
    return dict(args)


def control_line(data: bytes) -> None:
    """One control-socket line: always an answer dict, never an exception."""
    global _SERVER
    if _SERVER is None:
        _SERVER = ControlServer(_SCRATCH / "c.sock")
        for op in ("arm", "disarm", "mode", "takeoff", "param_get", "engage"):
            _SERVER.register(op, _echo)
    resp = asyncio.run(_SERVER.handle_line(data))
    assert isinstance(resp, dict) and isinstance(resp["ok"], bool)


def cli_args(data: bytes) -> None:
    """`ibvs` arguments (parsing only: nothing is run): parsed, or argparse's usage error."""
    from companion.cli import SUBCOMMANDS, build_parser

    words = data.decode("utf-8", "replace").split("\0")[:12]
    names = list(SUBCOMMANDS)
    if words and words[0][:1].isdigit():
        words[0] = names[int(words[0][0]) % len(names)]
    selected = words[0] if words and words[0] in SUBCOMMANDS else None
    parser = build_parser(selected)
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        try:
            parser.parse_args(words)
        except SystemExit as exc:
            assert exc.code in (0, 2), exc.code


TARGETS: dict[str, Callable[[bytes], None]] = {
    "frame_stream": frame_stream,
    "frame_stream_in_frame": frame_stream_in_frame,
    "frame_stream_jpeg": frame_stream_jpeg,
    "vision_frame": vision_frame,
    "config_file": config_file,
    "config_over_defaults": config_over_defaults,
    "calibration_file": calibration_file,
    "control_line": control_line,
    "cli_args": cli_args,
}


def seeds(name: str) -> list[bytes]:
    """A few valid inputs per target, so a short campaign starts deep inside the parser."""
    if name in _SEEDS_EXTRA:
        return _SEEDS_EXTRA[name]
    frame = fp.pack_frame(1, 40_000, np.zeros((120, 160, 3), np.uint8))
    tick = fp.pack_tick(2, 60_000)
    head = fp.pack_header(3, 1, 16, 8, fp.PIXEL_GRAY8)
    crc_bad = head[:40] + struct.pack("<I", zlib.crc32(head[:40]) ^ 1)
    defaults = (CONFIG_DIR / "companion_default.toml").read_bytes()
    calib = (Path(__file__).resolve().parents[2] / "deploy" / "camera_calibration.yaml")
    return {
        "frame_stream": [b"\0" * 6 + frame + tick, b"\0" * 6 + b"junk" + tick + crc_bad],
        "frame_stream_in_frame": [bytes(8) + bytes(100)],
        "frame_stream_jpeg": [bytes([15, 7, 0, 0, 0]), bytes([15, 7, 1, 200, 0]) + b"\xff\xc2"],
        "vision_frame": [bytes([3, 0, 1]) + os.urandom(64), bytes([0, 3, 1])],
        "config_file": [defaults, b'include = ["nope.toml"]\n'],
        "config_over_defaults": [b"[gains]\nk = 0.5\n", b'[service]\nclock = "lockstep"\n'],
        "calibration_file": [b"\0" + calib.read_bytes() if calib.exists() else b"\0"],
        "control_line": [b'{"op": "arm", "args": {"force": false}}', b'{"op": "ping"}'],
        "cli_args": [b"run\0--config\0x.toml", b"demo\0--seed\x003"],
    }[name]


# ------------------------------------------------------------------- MAVLink bytes, both sides

# The types each side reads; a frame is built around fuzzed payload bytes with a correct
# CRC, so the fuzzer reaches the decoders and handlers with arbitrary field values (NaN,
# infinities, huge stamps, any ids) instead of dying at the checksum.
_COMPANION_READS = ("HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU",
                    "LOCAL_POSITION_NED", "NAMED_VALUE_INT", "STATUSTEXT", "EXTENDED_SYS_STATE",
                    "COMMAND_ACK", "PARAM_VALUE", "TIMESYNC", "AUTOPILOT_VERSION", "SYS_STATUS")
_STANDIN_READS = ("HEARTBEAT", "SET_ATTITUDE_TARGET", "COMMAND_LONG", "COMMAND_INT",
                  "SET_MODE", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET",
                  "TIMESYNC", "SET_POSITION_TARGET_LOCAL_NED", "MISSION_REQUEST_LIST",
                  "NAMED_VALUE_INT", "SETUP_SIGNING", "MANUAL_CONTROL", "REQUEST_DATA_STREAM")


def _frames(data: bytes, names: tuple[str, ...]) -> list[bytes]:
    """MAVLink 2 frames (valid CRC) made from the fuzz input; raw junk now and then."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    src = _Bytes(data)
    out: list[bytes] = []
    seq = 0
    while src.pos < len(src.data) and len(out) < 16:
        kind = src.uint()
        if kind % 16 == 0:  # a junk datagram
            out.append(src.take(src.uint() % 64))
            continue
        name = names[kind % len(names)]
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
        cls = mavlink.mavlink_map[msg_id]
        sysid = 1 if src.uint() % 4 else src.uint()
        compid = 1 if src.uint() % 4 else src.uint()
        payload = src.take(cls.unpacker.size)  # a short one is a truncated MAVLink 2 payload
        header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid,
                             msg_id & 0xFFFF, msg_id >> 16)
        crc = mavlink.x25crc(header[1:] + payload)
        crc.accumulate(struct.pack("B", cls.crc_extra))
        out.append(header + payload + struct.pack("<H", crc.crc))
        seq += 1
    return out


_COMPANION = None


class _Sink:
    """The part of a pymavlink connection a link sends through, dropping everything."""

    def write(self, data: bytes) -> None:
        pass

    def close(self) -> None:
        pass


def _companion():
    """A companion service on a link that is never opened: datagrams are fed directly."""
    global _COMPANION
    if _COMPANION is None:
        from companion.link.mavlink_link import AutopilotIdentity, MavlinkLink
        from companion.service.service import CompanionService

        cfg = load_companion_config(CONFIG_DIR / "companion_default.toml")
        cfg = cfg.model_copy(update={"service": cfg.service.model_copy(update={
            "log_dir": str(_SCRATCH / "logs"), "tlog": False})})
        link = MavlinkLink("udpout:127.0.0.1:9")
        link.attach_connection(_Sink())  # what the link answers (TIMESYNC, ...) is dropped
        link.identity = AutopilotIdentity(1, 1, "px4", 2, 12)
        service = CompanionService(cfg, link=link, open_camera=False, control_socket=False)
        service.inputs.subscribe(link)
        _COMPANION = (service, link)
    return _COMPANION


def mavlink_to_companion(data: bytes) -> None:
    """Datagrams on the companion's MAVLink port (any type it reads, any values, junk): the
    link and the service take them without an exception, and the service still steps."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.link.datagrams import split_clean_datagram

    service, link = _companion()
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    for datagram in _frames(data, _COMPANION_READS):
        msgs = split_clean_datagram(mav, datagram, link.router.wants_decoded)
        if msgs is None:
            msgs = [m for m in (mav.parse_buffer(datagram) or []) if m.get_type() != "BAD_DATA"]
        for msg in msgs:
            link.router.handle(msg)
    now = service.pacer.clock.now()
    assert math.isfinite(now), f"the service clock is {now}"
    service.step(now)
    import json

    json.dumps(service.status(), default=str)


_STANDIN = None


def mavlink_to_standin(data: bytes) -> None:
    """Datagrams on the stand-in's links: parsed and handled without an exception (a bad
    value is counted), and the autopilot still steps."""
    global _STANDIN
    from collections import Counter

    from sim.autopilot.core import Autopilot, AutopilotSettings
    from sim.mavlink_io.framing import Parser
    from tests.sim.test_autopilot import FakeFC, FakeTruth

    if _STANDIN is None:
        fc, truth = FakeFC(), FakeTruth()
        ap = Autopilot(AutopilotSettings(dialect="px4"), fc, home_ned=(0.0, 0.0, 0.0))
        ap.add_link(0, "onboard")
        ap.observe(0.0, truth)
        _STANDIN = [ap, truth, Parser(Counter()), 0.0]
    ap, truth, parser, t = _STANDIN
    for datagram in _frames(data, _STANDIN_READS):
        for msg in parser.feed(datagram):
            ap.handle(msg, 0)
    _STANDIN[3] = t = t + 0.01
    ap.step(t, truth)
    ap.take_outbox()


TARGETS["mavlink_to_companion"] = mavlink_to_companion
TARGETS["mavlink_to_standin"] = mavlink_to_standin
_SEEDS_EXTRA = {"mavlink_to_companion": [bytes(range(1, 200)), b"\x01\x01\x01" + bytes(60)],
                "mavlink_to_standin": [bytes(range(1, 200)), b"\x02\x01\x01" + bytes(60)]}
