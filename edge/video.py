"""Tello video: H.264 datagrams -> access units -> decoded frames -> JPEG on Zenoh, newest frame wins.

The Tello cuts each access unit (one frame, with SPS/PPS before keyframes) into 1460-byte UDP
datagrams; a shorter datagram ends the frame. Every access unit is decoded (P-frames need their
predecessors, so dropping before the decoder would corrupt the picture until the next keyframe);
only the JPEG encoding and the publish keep just the newest decoded frame, so a slow consumer or
a CPU hiccup drops frames instead of growing a queue and adding lag.

We hand each access unit to the decoder as a packet of its own rather than through FFmpeg's
parser: the parser holds a frame back until the next start code arrives, adding one frame (33 ms).
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import av
import numpy as np
from av.codec.context import Flags

from edge.tello import VIDEO_DATAGRAM, bind_exclusive

log = logging.getLogger(__name__)


@dataclass
class AccessUnit:
    data: bytes
    #: Arrival of its last datagram: time.monotonic_ns() and time.time_ns() (for stamp_ns).
    last_rx_mono_ns: int
    last_rx_wall_ns: int
    index: int


class Reassembler:
    """Datagrams -> access units (a datagram shorter than ``full`` bytes ends one)."""

    def __init__(self, full: int = VIDEO_DATAGRAM, max_bytes: int = 2 * 1024 * 1024) -> None:
        self.full = full
        self.max_bytes = max_bytes
        self._parts: list[bytes] = []
        self._size = 0
        self.units = 0
        self.overflows = 0

    def push(self, datagram: bytes) -> bytes | None:
        """Add one datagram; returns a complete access unit when this one ends it."""
        self._parts.append(datagram)
        self._size += len(datagram)
        if self._size > self.max_bytes:
            # A lost short datagram would glue frames together forever: cut our losses.
            self.overflows += 1
            self._parts.clear()
            self._size = 0
            return None
        if len(datagram) < self.full:
            au = b"".join(self._parts)
            self._parts.clear()
            self._size = 0
            self.units += 1
            return au
        return None


class H264Decoder:
    """Decodes Annex-B access units to RGB frames (PyAV, low delay, no frame threading)."""

    def __init__(self) -> None:
        self._ctx = av.CodecContext.create("h264", "r")
        # Frame threading delays output by one frame per thread: slices only.
        self._ctx.thread_type = "SLICE"
        self._ctx.thread_count = 1
        self._ctx.flags = int(self._ctx.flags) | int(Flags.low_delay)
        self.errors = 0
        self.frames = 0

    def decode(self, au: bytes) -> list[av.VideoFrame]:
        try:
            frames = list(self._ctx.decode(av.Packet(au)))
        except (av.error.FFmpegError, ValueError) as e:
            # Missing reference (stream joined mid-GOP) or a lost datagram: wait for the next keyframe.
            self.errors += 1
            if self.errors == 1:
                log.warning("H.264 decode error (%s); further ones are counted", e)
            return []
        self.frames += len(frames)
        return frames


FrameSink = Callable[[np.ndarray, AccessUnit], None]


class VideoReceiver:
    """Receives the Tello's video on ``port`` and decodes it in one thread.

    ``newest()`` gives the newest decoded RGB frame with its access unit's metadata; ``sink``, when
    set, is called on a separate publisher thread with the newest frame only (newest wins).
    """

    def __init__(
        self, port: int, bind_ip: str = "0.0.0.0", sink: FrameSink | None = None, source_ip: str | None = None
    ) -> None:
        self.port = port
        self.bind_ip = bind_ip
        #: Only datagrams from this address are video (the drone's); None: any.
        self.source_ip = source_ip
        self.sink = sink
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Condition()
        self._newest: tuple[np.ndarray, AccessUnit] | None = None
        self._pending = False
        self.reassembler = Reassembler()
        self.decoder = H264Decoder()
        self.datagrams = 0
        self.foreign = 0
        self.skipped = 0
        self.last_frame_monotonic = 0.0

    def start(self) -> VideoReceiver:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # A keyframe is ~35 kB; a big receive buffer rides out a scheduling hiccup without loss.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        bind_exclusive(s, self.bind_ip, self.port, "Tello video (--tello-video-port)")
        s.settimeout(0.2)
        self._sock = s
        if self.source_ip:
            self.source_ip = socket.gethostbyname(self.source_ip)
        self._threads = [threading.Thread(target=self._recv_loop, name="video-recv", daemon=True)]
        if self.sink is not None:
            self._threads.append(threading.Thread(target=self._sink_loop, name="video-publish", daemon=True))
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        for t in self._threads:
            t.join(1.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def frame_age_s(self) -> float:
        if self.last_frame_monotonic == 0.0:
            return float("inf")
        return time.monotonic() - self.last_frame_monotonic

    def newest(self) -> tuple[np.ndarray, AccessUnit] | None:
        with self._lock:
            return self._newest

    def _recv_loop(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if self.source_ip and addr[0] != self.source_ip:
                self.foreign += 1
                continue
            self.datagrams += 1
            au = self.reassembler.push(data)
            if au is None:
                continue
            unit = AccessUnit(au, time.monotonic_ns(), time.time_ns(), self.reassembler.units)
            for frame in self.decoder.decode(au):
                rgb = frame.to_ndarray(format="rgb24")
                with self._lock:
                    if self._pending:
                        self.skipped += 1
                    self._newest = (rgb, unit)
                    self._pending = True
                    self.last_frame_monotonic = time.monotonic()
                    self._lock.notify_all()

    def _sink_loop(self) -> None:
        assert self.sink is not None
        while not self._stop.is_set():
            with self._lock:
                while not self._pending and not self._stop.is_set():
                    self._lock.wait(0.2)
                if self._stop.is_set() or self._newest is None:
                    continue
                item = self._newest
                self._pending = False
            try:
                self.sink(*item)
            except Exception:
                log.exception("frame sink failed")
