"""Tello video: H.264 datagrams -> access units -> decoded frames -> JPEG on Zenoh, newest frame wins.

The Tello cuts each access unit (one frame, with SPS/PPS before keyframes) into 1460-byte UDP
datagrams; a shorter datagram ends the frame. Every access unit is decoded (P-frames need their
predecessors, so dropping before the decoder would corrupt the picture until the next keyframe);
only the JPEG encoding and the publish keep just the newest decoded frame, so a slow consumer or
a CPU hiccup drops frames instead of growing a queue and adding lag.

We hand each access unit to the decoder as a packet of its own rather than through FFmpeg's
parser: the parser holds a frame back until the next start code arrives, adding one frame (33 ms).

Video must never stop for good while the drone is there (once in about 16 SITL flights it did:
``takeoff refused: no video frame for 16.6 s``). The paths that could end it, and what now happens:

- an empty access unit (a zero-length datagram): handed to FFmpeg it is the *flush* packet, after
  which the decoder answers every packet with End of file, for ever. Empty units are skipped, and
  an End of file from the decoder rebuilds it;
- a decoder that takes access units but gives no picture for ``decoder_stall_s`` (whatever the
  reason) is rebuilt, at most once per that time (a rebuilt one starts at the next keyframe);
- any exception while handling one datagram (a decode, a colour conversion) is counted, never
  allowed to end the receiving thread; a socket error ends it, and :meth:`VideoReceiver.restart`
  (the relay's video watchdog calls it, see ``edge.relay``) rebuilds the socket, the reassembler,
  the decoder and the thread.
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
from av.video.codeccontext import VideoCodecContext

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


def _codec() -> VideoCodecContext:
    ctx = av.CodecContext.create("h264", "r")
    # Frame threading delays output by one frame per thread: slices only.
    ctx.thread_type = "SLICE"
    ctx.thread_count = 1
    ctx.flags = int(ctx.flags) | int(Flags.low_delay)
    return ctx


class H264Decoder:
    """Decodes Annex-B access units to RGB frames (PyAV, low delay, no frame threading).

    It cannot be left dead: an empty unit is skipped (FFmpeg would take it as the end of the
    stream), and a decoder that says End of file anyway is rebuilt (:meth:`reset`).
    """

    def __init__(self) -> None:
        self._ctx = _codec()
        self.errors = 0
        self.frames = 0
        self.empty = 0
        #: Times the codec was rebuilt (End of file, or a stall seen by the receiver).
        self.resets = 0

    def reset(self) -> None:
        """A fresh codec: it decodes again from the next keyframe (SPS/PPS come before each)."""
        self._ctx = _codec()
        self.resets += 1

    def decode(self, au: bytes) -> list[av.VideoFrame]:
        if not au:
            # av.Packet(b"") is the flush packet: after it the codec is at End of file for ever.
            self.empty += 1
            return []
        try:
            frames = list(self._ctx.decode(av.Packet(au)))
        except av.error.EOFError:
            self.errors += 1
            log.warning("H.264 decoder at End of file: rebuilt")
            self.reset()
            return []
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
    :meth:`restart` rebuilds the socket, reassembler, decoder and receiving thread (the publisher
    thread and the counters stay).
    """

    def __init__(
        self,
        port: int,
        bind_ip: str = "0.0.0.0",
        sink: FrameSink | None = None,
        source_ip: str | None = None,
        decoder_stall_s: float = 1.5,
    ) -> None:
        self.port = port
        self.bind_ip = bind_ip
        #: Only datagrams from this address are video (the drone's); None: any.
        self.source_ip = source_ip
        self.sink = sink
        #: Access units arriving but no picture for this long: rebuild the decoder (s; 0: never).
        self.decoder_stall_s = decoder_stall_s
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        #: Ends the current receiving thread only (a restart), not the publisher.
        self._gen_stop = threading.Event()
        self._recv: threading.Thread | None = None
        self._publisher: threading.Thread | None = None
        self._restart_lock = threading.Lock()
        self._lock = threading.Condition()
        self._newest: tuple[np.ndarray, AccessUnit] | None = None
        self._pending = False
        self.reassembler = Reassembler()
        self.decoder = H264Decoder()
        self.datagrams = 0
        self.foreign = 0
        self.skipped = 0
        #: Datagrams whose handling raised (counted; the thread goes on).
        self.failures = 0
        self.sink_failures = 0
        #: Rebuilds by :meth:`restart`, and decoders rebuilt for a stall (beyond the decoder's own).
        self.restarts = 0
        self.decoder_stalls = 0
        #: The socket error that ended the receiving thread, if one did (None: running or stopped).
        self.recv_error: str | None = None
        self.last_frame_monotonic = 0.0
        self.last_datagram_monotonic = 0.0

    def start(self) -> VideoReceiver:
        if self.source_ip:
            self.source_ip = socket.gethostbyname(self.source_ip)
        self._open()
        if self.sink is not None:
            self._publisher = threading.Thread(target=self._sink_loop, name="video-publish", daemon=True)
            self._publisher.start()
        return self

    def _open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # A keyframe is ~35 kB; a big receive buffer rides out a scheduling hiccup without loss.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        bind_exclusive(s, self.bind_ip, self.port, "Tello video (--tello-video-port)")
        s.settimeout(0.2)
        self._sock = s
        self._gen_stop = threading.Event()
        self.recv_error = None
        self._recv = threading.Thread(
            target=self._recv_loop, args=(s, self._gen_stop), name="video-recv", daemon=True
        )
        self._recv.start()

    def _close_socket(self) -> None:
        self._gen_stop.set()
        if self._recv is not None:
            self._recv.join(1.0)
            self._recv = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def restart(self) -> None:
        """Rebuild the receiving side: socket (same port), reassembler, decoder, thread.

        Raises :class:`edge.tello.PortInUseError` if another process took the port meanwhile.
        """
        with self._restart_lock:
            if self._stop.is_set():
                return
            self._close_socket()
            self.reassembler = Reassembler()
            self.decoder = H264Decoder()
            self.restarts += 1
            self._open()

    @property
    def receiving(self) -> bool:
        """The receiving thread runs (False after a socket error ended it, until a restart)."""
        return self._recv is not None and self._recv.is_alive()

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        with self._restart_lock:
            self._close_socket()
        if self._publisher is not None:
            self._publisher.join(1.0)

    def frame_age_s(self) -> float:
        if self.last_frame_monotonic == 0.0:
            return float("inf")
        return time.monotonic() - self.last_frame_monotonic

    def newest(self) -> tuple[np.ndarray, AccessUnit] | None:
        with self._lock:
            return self._newest

    def _recv_loop(self, sock: socket.socket, stop: threading.Event) -> None:
        last_progress = time.monotonic()
        while not stop.is_set() and not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError as e:
                if not stop.is_set() and not self._stop.is_set():
                    # Said, and left to the watchdog's restart: never a silent end of video.
                    self.recv_error = f"{type(e).__name__}: {e}"
                    log.warning("video socket failed (%s): receiving stopped until a restart", e)
                return
            if self.source_ip and addr[0] != self.source_ip:
                self.foreign += 1
                continue
            self.datagrams += 1
            self.last_datagram_monotonic = time.monotonic()
            try:
                now = time.monotonic()
                if self._handle(data):
                    last_progress = now
                elif (
                    self.decoder_stall_s > 0
                    and self.reassembler.units > 0
                    and now - max(last_progress, self.last_frame_monotonic) > self.decoder_stall_s
                ):
                    # Units arrive, pictures do not: whatever state the decoder is in, start afresh.
                    self.decoder_stalls += 1
                    log.warning(
                        "video: no picture for %.1f s while datagrams arrive: decoder rebuilt",
                        self.decoder_stall_s,
                    )
                    self.decoder.reset()
                    last_progress = time.monotonic()
            except Exception:
                self.failures += 1
                if self.failures == 1:
                    log.exception("video datagram handling failed; further failures are counted")

    def _handle(self, data: bytes) -> bool:
        """One datagram in; True when it completed a unit that decoded to at least one picture."""
        au = self.reassembler.push(data)
        if au is None:
            return False
        unit = AccessUnit(au, time.monotonic_ns(), time.time_ns(), self.reassembler.units)
        got = False
        for frame in self.decoder.decode(au):
            rgb = frame.to_ndarray(format="rgb24")
            got = True
            with self._lock:
                if self._pending:
                    self.skipped += 1
                self._newest = (rgb, unit)
                self._pending = True
                self.last_frame_monotonic = time.monotonic()
                self._lock.notify_all()
        return got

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
                self.sink_failures += 1
                if self.sink_failures == 1:
                    log.exception("frame sink failed; further failures are counted")
