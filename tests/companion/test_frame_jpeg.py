"""JPEG records (pixel format 3, docs/FRAME_PROTOCOL.md "JPEG records"): encoded by the
stand-in's frame server, decoded by the companion's SimSource over a real loopback socket,
byte-for-byte deterministic, validated, and an undecodable one dropped by name while the
stream goes on."""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest

from companion.config import CONFIG_DIR, CameraConfig, TargetsConfig, read_toml, validate
from companion.io import frame_protocol as fp
from companion.io.camera_sources import open_source
from companion.io.jpeg_codec import JpegError, decode_jpeg
from sim.camera.frame_encoder import EncodeJob, encode_jpeg, jpeg_record
from sim.camera.frame_server import FrameServer, FrameServerError
from sim.camera.renderer import CameraRenderer
from sim.config import FramesConfig, load_sim_config

pytestmark = pytest.mark.timeout(60)
W, H = 64, 48


def _rendered(seed: int, position=(0.1, -0.05, -1.2)) -> np.ndarray:
    camera = validate(CameraConfig, read_toml(CONFIG_DIR / "camera_default.toml")["camera"])
    targets = validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
    renderer = CameraRenderer(camera, targets, np.random.default_rng(seed), noise_std=2.0)
    return renderer.render(np.array(position), np.array([1.0, 0.0, 0.0, 0.0]))


def _img(i: int) -> np.ndarray:
    """A smooth picture (JPEG's kind of image) that differs per frame."""
    y, x = np.mgrid[0:H, 0:W]
    base = (x * 3 + y * 2 + 17 * i) % 256
    return np.dstack([base, 255 - base, (base + 80) % 256]).astype(np.uint8)


def _wait_for_clients(server: FrameServer, n: int = 1) -> None:
    deadline = time.monotonic() + 5.0
    while server.clients < n:
        assert time.monotonic() < deadline, "client never connected"
        time.sleep(0.01)


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    data = bytearray()
    deadline = time.monotonic() + 5.0
    while len(data) < n:
        assert time.monotonic() < deadline, f"only {len(data)} of {n} bytes arrived"
        chunk = sock.recv(n - len(data))
        assert chunk, "the server closed the stream"
        data += chunk
    return bytes(data)


def test_server_encodes_and_sim_source_decodes_what_libjpeg_gives_in_lockstep():
    """Each frame the companion takes at its tick is exactly libjpeg's decoding of the
    frame's JPEG at the configured quality, with its seq and exposure time."""
    images = [_rendered(0, (0.02 * i, 0.0, -1.2)) for i in range(4)]
    server = FrameServer(port=0, lockstep=True, encoding="mjpeg", jpeg_quality=80)
    with server, open_source(server.url, expected_size=(640, 480)) as src:
        _wait_for_clients(server)
        for i, image in enumerate(images):
            server.publish(image, exposure_us=40_000 * i + 3, seq=i)
            server.publish_tick(40_000 * i + 20_000)
            frame = src.frame_at_tick(40_000 * i + 20_000, timeout_s=5.0)
            assert frame is not None and (frame.seq, frame.exposure_us) == (i, 40_000 * i + 3)
            expected = cv2.imdecode(np.frombuffer(encode_jpeg(image, 80), np.uint8),
                                    cv2.IMREAD_COLOR)
            assert np.array_equal(frame.image, expected)
            assert frame.flags & fp.FLAG_LOCKSTEP
        stats = src.stats()
        assert stats["decoded"] == 4 and stats["decode_errors"] == 0
        assert stats["decode_mean_ms"] > 0  # the decode cost is counted
        assert server.stats()["encoded"] == 4 and server.stats()["encoding"] == "mjpeg"


def test_grey_frames_come_back_grey():
    grey = _img(1)[:, :, 0].copy()
    frames = fp.FrameDecoder(strict=True).feed(
        fp.pack_jpeg_frame(0, 0, W, H, encode_jpeg(grey, 90)))
    assert frames[0].image.shape == (H, W)
    # quality 90 on a smooth ramp: well under one grey level of 256 on average
    assert np.abs(frames[0].image.astype(int) - grey).mean() < 1.0


def test_the_same_seed_gives_the_same_bytes_on_the_wire():
    """Two stand-ins rendering the same pose from the same seed send identical records:
    rendering and libjpeg's integer DCT are both deterministic."""
    received = []
    for _ in range(2):
        image = _rendered(seed=7)
        raw_header = fp.pack_header(5, 1000, 640, 480, fp.PIXEL_BGR8, fp.FLAG_LOCKSTEP)
        parts, is_jpeg = jpeg_record(EncodeJob(5, 1000, image, fp.FLAG_LOCKSTEP, raw_header), 80)
        assert is_jpeg
        expected = b"".join(bytes(p) for p in parts)
        with FrameServer(port=0, lockstep=True, encoding="mjpeg", jpeg_quality=80) as server:
            sock = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
            with sock:
                _wait_for_clients(server)
                server.publish(image, exposure_us=1000, seq=5)
                record = _recv_exactly(sock, len(expected))
        assert record == expected
        received.append(record)
    assert received[0] == received[1]
    header = fp.parse_header(received[0])
    assert header.pixel_format == fp.PIXEL_JPEG and (header.width, header.height) == (640, 480)
    assert header.payload_len < 640 * 480 * 3  # compressed: smaller than the raw frame


def test_a_jpeg_header_is_validated():
    with pytest.raises(fp.FrameProtocolError, match="needs the JPEG's payload_len"):
        fp.pack_header(0, 0, W, H, fp.PIXEL_JPEG)
    limit = fp.jpeg_payload_limit(W, H)
    for bad in (3, limit + 1):
        with pytest.raises(fp.FrameProtocolError, match=f"payload_len {bad} outside"):
            fp.pack_header(0, 0, W, H, fp.PIXEL_JPEG, payload_len=bad)
        good = fp.pack_header(0, 0, W, H, fp.PIXEL_JPEG, payload_len=100)
        head = bytearray(good[:40])
        head[36:40] = bad.to_bytes(4, "little")
        forged = bytes(head) + fp._CRC.pack(fp.zlib.crc32(bytes(head)))
        with pytest.raises(fp.FrameProtocolError, match="JPEG"):
            fp.parse_header(forged)
    # a JPEG header larger than the camera is refused before its payload, as a raw one
    big = fp.pack_header(0, 0, 4000, 3000, fp.PIXEL_JPEG, payload_len=100)
    with pytest.raises(fp.FrameProtocolError, match="larger than the camera"):
        fp.FrameDecoder(strict=True, max_size=(W, H)).feed(big)


def _progressive() -> bytes:
    ok, buf = cv2.imencode(".jpg", _img(0), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    return buf.tobytes()


def _png() -> bytes:
    ok, buf = cv2.imencode(".png", _img(0))
    assert ok
    return buf.tobytes()


_GOOD = encode_jpeg(_img(0), 80)
CORRUPT = {
    "not a JPEG": (_png(), "no start-of-image"),
    "cut short": (_GOOD[:-40], "no end-of-image"),
    "another size": (encode_jpeg(_img(0)[:24, :32].copy(), 80), "is 32x24 but its record"),
    "progressive": (_progressive(), "not baseline"),
    "no frame header": (_GOOD[:2] + b"\xff\xda" + bytes(40) + b"\xff\xd9", "no frame header"),
    "broken marker": (_GOOD[:2] + b"\x00" * 60 + b"\xff\xd9", "no marker at byte 2"),
}


@pytest.mark.parametrize("name", list(CORRUPT))
def test_an_undecodable_jpeg_is_counted_named_and_dropped(name):
    payload, reason = CORRUPT[name]
    stream = (fp.pack_jpeg_frame(5, 1, W, H, payload) + fp.pack_jpeg_frame(6, 2, W, H, _GOOD)
              + fp.pack_tick(6, 3))
    dec = fp.FrameDecoder(max_size=(W, H))
    frames = dec.feed(stream)
    assert [f.seq for f in frames] == [6, 6] and not frames[0].is_tick and frames[1].is_tick
    assert dec.decode_errors == 1 and dec.errors == 0  # the framing itself was right
    assert dec.last_decode_error.startswith("frame 5: undecodable JPEG")
    assert reason in dec.last_decode_error
    with pytest.raises(fp.FrameProtocolError, match=reason):
        fp.FrameDecoder(strict=True).feed(stream)
    with pytest.raises(JpegError, match=reason):
        decode_jpeg(payload, W, H)


def test_sim_source_survives_undecodable_jpegs_and_names_them():
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    src = open_source(f"sim://127.0.0.1:{port}", expected_size=(W, H))
    conn, _ = listener.accept()
    try:
        # More bad JPEGs in a row than the corrupt headers that make it reconnect: a bad
        # payload in a good record is not a broken stream.
        bad = b"".join(fp.pack_jpeg_frame(k, k, W, H, CORRUPT["cut short"][0])
                       for k in range(src.MAX_ERRORS_BEFORE_RECONNECT + 2))
        conn.sendall(bad + fp.pack_jpeg_frame(20, 99, W, H, _GOOD))
        frame = src.read(timeout_s=5.0)
        assert frame.seq == 20 and frame.exposure_us == 99 and frame.image.shape == (H, W, 3)
        stats = src.stats()
        assert stats["decode_errors"] == src.MAX_ERRORS_BEFORE_RECONNECT + 2
        assert stats["reconnects"] == 0 and stats["errors"] >= stats["decode_errors"]
        assert "undecodable JPEG" in stats["last_error"] and "no end-of-image" in stats["last_error"]
    finally:
        src.close()
        conn.close()
        listener.close()


def test_encoding_settings_are_checked():
    with pytest.raises(FrameServerError, match="unknown frame encoding 'h264'"):
        FrameServer(port=0, encoding="h264")
    with pytest.raises(FrameServerError, match="jpeg_quality must be 1..100"):
        FrameServer(port=0, encoding="mjpeg", jpeg_quality=0)
    with pytest.raises(ValueError, match="encoding"):
        FramesConfig(encoding="h264")
    with pytest.raises(ValueError, match="jpeg_quality"):
        FramesConfig(jpeg_quality=101)
    frames = load_sim_config().frames
    assert (frames.encoding, frames.jpeg_quality) == ("mjpeg", 80)  # the demo's default
