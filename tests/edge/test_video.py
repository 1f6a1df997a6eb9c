"""Video path: real libx264 access units cut as the Tello cuts them, reassembled and decoded."""

from __future__ import annotations

import socket
import time

import numpy as np

from edge.video import H264Decoder, Reassembler, VideoReceiver
from shared.transport import wait_until
from sim.tello import VIDEO_DATAGRAM, H264Stream, split_access_unit
from tests.conftest import free_port


def _frames(n: int) -> list[np.ndarray]:
    out = []
    for i in range(n):
        img = np.zeros((240, 320, 3), np.uint8)
        img[:, :, 0] = (np.arange(320) * 0.8 + i * 5) % 256
        img[40 + i : 120 + i, 100:200, 1] = 255
        out.append(img)
    return out


def test_split_always_ends_with_a_short_datagram() -> None:
    for n in (1, VIDEO_DATAGRAM - 1, VIDEO_DATAGRAM, 2 * VIDEO_DATAGRAM, 2 * VIDEO_DATAGRAM + 7):
        parts = split_access_unit(bytes(n))
        assert b"".join(parts)[:n] == bytes(n)
        assert all(len(p) == VIDEO_DATAGRAM for p in parts[:-1]) and len(parts[-1]) < VIDEO_DATAGRAM


def test_reassemble_and_decode_960x720() -> None:
    enc = H264Stream((960, 720), 30.0)
    r, dec = Reassembler(), H264Decoder()
    decoded = []
    for img in _frames(35):
        for au in enc.encode(img):
            got = None
            for part in split_access_unit(au):
                got = r.push(part) or got
            assert got is not None and got[: len(au)] == au
            decoded += dec.decode(got)
    # Low delay: one picture out per access unit in, none held back.
    assert len(decoded) == 35 and dec.errors == 0
    assert (decoded[0].width, decoded[0].height) == (960, 720)


def test_receiver_joins_mid_stream_and_recovers_at_the_next_keyframe() -> None:
    port = free_port(socket.SOCK_DGRAM)
    got: list[tuple[int, int]] = []
    rx = VideoReceiver(port, "127.0.0.1", sink=lambda rgb, au: got.append(rgb.shape[:2])).start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        enc = H264Stream((960, 720), 30.0)
        for i, img in enumerate(_frames(45)):
            for au in enc.encode(img):
                if i < 5:
                    continue  # joined late: P-frames without their keyframe
                for part in split_access_unit(au):
                    tx.sendto(part, ("127.0.0.1", port))
            time.sleep(0.002)  # pace like a stream so the loopback buffer never overflows
        assert wait_until(lambda: len(got) > 0 and rx.decoder.frames >= 14, 5.0)
        assert got[0] == (720, 960)
    finally:
        tx.close()
        rx.stop()


def _stream(tx: socket.socket, port: int, enc: H264Stream, frames: list[np.ndarray]) -> None:
    for img in frames:
        for au in enc.encode(img):
            for part in split_access_unit(au):
                tx.sendto(part, ("127.0.0.1", port))
        time.sleep(0.002)  # pace like a stream so the loopback buffer never overflows


def test_an_empty_datagram_does_not_end_video() -> None:
    # FFmpeg takes an empty packet as "flush": the old decoder then said End of file for ever.
    port = free_port(socket.SOCK_DGRAM)
    rx = VideoReceiver(port, "127.0.0.1").start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        enc = H264Stream((320, 240), 30.0)
        _stream(tx, port, enc, _frames(10))
        assert wait_until(lambda: rx.decoder.frames >= 10, 5.0)
        tx.sendto(b"", ("127.0.0.1", port))
        _stream(tx, port, enc, _frames(10))
        assert wait_until(lambda: rx.decoder.frames >= 20, 5.0), (rx.decoder.frames, rx.decoder.errors)
        assert rx.decoder.empty == 1 and rx.decoder.errors == 0
    finally:
        tx.close()
        rx.stop()


def test_decoder_at_end_of_file_is_rebuilt() -> None:
    enc = H264Stream((320, 240), 30.0)
    dec = H264Decoder()
    aus = [au for img in _frames(40) for au in enc.encode(img)]
    for au in aus[:5]:
        dec.decode(au)
    dec._ctx.decode(None)  # the codec drained by someone: End of file from now on (a real FFmpeg state)
    for au in aus[5:]:
        dec.decode(au)
    # Rebuilt at the first End of file; it decodes again from the next keyframe (frame 30).
    assert dec.resets == 1 and dec.frames >= 5 + 10, (dec.frames, dec.errors)


def test_a_failed_socket_is_said_and_a_restart_brings_video_back() -> None:
    port = free_port(socket.SOCK_DGRAM)
    rx = VideoReceiver(port, "127.0.0.1").start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        enc = H264Stream((320, 240), 30.0)
        _stream(tx, port, enc, _frames(5))
        assert wait_until(lambda: rx.decoder.frames >= 5, 5.0)
        assert rx._sock is not None
        rx._sock.close()  # the fault: the socket fails under the receiving thread
        assert wait_until(lambda: not rx.receiving, 3.0) and rx.recv_error is not None
        rx.restart()
        assert rx.receiving and rx.restarts == 1 and rx.recv_error is None
        enc = H264Stream((320, 240), 30.0)  # a new stream starts with a keyframe
        _stream(tx, port, enc, _frames(5))
        assert wait_until(lambda: rx.decoder.frames >= 5, 5.0), rx.decoder.frames
    finally:
        tx.close()
        rx.stop()
