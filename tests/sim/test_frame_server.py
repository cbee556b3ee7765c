"""The stand-in's frame server: every client gets frames, a slow client gets the newest frame
(older ones are dropped, not queued), publish never blocks, clients come and go."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from companion.io.frame_protocol import FrameDecoder
from sim.camera.frame_server import FrameServer, FrameServerError

pytestmark = pytest.mark.timeout(60)
SHAPE = (480, 640, 3)


def _connect(server: FrameServer) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
    deadline = time.monotonic() + 5.0
    while server.clients < 1:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    return sock


def _drain(sock: socket.socket, decoder: FrameDecoder, want_seq: int) -> list:
    frames = []
    deadline = time.monotonic() + 10.0
    while not frames or frames[-1].seq != want_seq:
        assert time.monotonic() < deadline, "newest frame never arrived"
        frames += decoder.feed(sock.recv(1 << 20))
    return frames


def test_slow_client_gets_the_newest_frame_and_publish_does_not_block():
    images = [np.full(SHAPE, i, np.uint8) for i in range(40)]
    with FrameServer(port=0) as server:
        sock = _connect(server)
        try:
            t0 = time.perf_counter()
            for i, img in enumerate(images):  # the client reads nothing meanwhile
                server.publish(img, exposure_us=i * 40_000)
            publish_s = time.perf_counter() - t0
            assert server.dropped > 0  # 36 MB cannot sit in socket buffers
            frames = _drain(sock, FrameDecoder(strict=True), want_seq=39)
        finally:
            sock.close()
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(seqs) < 40
    assert all(int(f.image[0, 0, 0]) == f.seq for f in frames)
    assert publish_s < 5.0  # generous: it only must not wait for the reader


def test_two_clients_and_a_disconnect():
    with FrameServer(port=0) as server:
        a = _connect(server)
        b = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
        deadline = time.monotonic() + 5.0
        while server.clients < 2:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        b.close()
        img = np.zeros((4, 4), np.uint8)
        for i in range(3):
            server.publish(img, exposure_us=i)
            time.sleep(0.02)
        assert server.flush(timeout_s=5.0)
        frames = _drain(a, FrameDecoder(strict=True), want_seq=2)
        assert [f.seq for f in frames] == [0, 1, 2]
        deadline = time.monotonic() + 5.0
        while server.clients != 1:
            assert time.monotonic() < deadline, "dead client not dropped"
            time.sleep(0.01)
        a.close()


def test_port_in_use_and_misuse_are_clear_errors():
    with FrameServer(port=0) as server, pytest.raises(FrameServerError, match="cannot listen"):
        FrameServer(port=server.port).start()
    with pytest.raises(FrameServerError, match="loopback only"):
        FrameServer(host="0.0.0.0")
    with pytest.raises(FrameServerError, match="before start"):
        FrameServer(port=0).publish(np.zeros((2, 2), np.uint8), 0)
