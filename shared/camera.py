"""Tello camera facts and the image helpers every camera (JPEG) and depth-view (PNG) user shares.

Decoding never trusts the sender: the payload must be the format its key says (JPEG on
``camera``, PNG on ``depth``), and the image's dimensions are read from the image itself (the
JPEG frame header, the PNG ``IHDR``; an attachment is only the sender's word) and bounded before
a single pixel is decoded, so a 3 MB file that would decode to 16000x16000 costs nothing.
"""

from __future__ import annotations

import cv2
import numpy as np

from shared.keys import PAYLOAD_LIMITS
from shared.messages import CameraHeader, MessageError

#: Tello camera: 960x720, ~82.6 deg diagonal, i.e. about 70 x 56 degrees (4:3), fixed, forward.
TELLO_WIDTH = 960
TELLO_HEIGHT = 720
HFOV_DEG = 70.0
VFOV_DEG = 56.0
#: Frames bigger than this are refused before decoding (a 960x720 JPEG is ~50-150 KB).
MAX_JPEG_BYTES = PAYLOAD_LIMITS["camera"]
#: Larger images are refused before decoding: 4096x4096 RGB is 50 MB decoded.
MAX_PIXELS = 4096 * 4096
#: Either side longer than this is refused (the camera header's own bound).
MAX_SIDE = 8192
#: A real JPEG reaches its frame header within a handful of segments (APPn, DQT, DHT); a parse
#: that needs more steps is looking at garbage and stops, so the scan stays cheap on any input.
_MAX_JPEG_STEPS = 256
# Start-of-frame markers: C0-CF except DHT (C4), JPG (C8) and DAC (CC).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def jpeg_size(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(width, height) from a JPEG's frame header (SOFn), without decoding; raises
    :class:`MessageError` when ``data`` is not a JPEG or its header cannot be found."""
    buf = memoryview(data)
    n = len(buf)
    if n < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        raise MessageError("not_jpeg", f"payload of {n} bytes does not start with a JPEG SOI marker")
    i = 2
    for _ in range(_MAX_JPEG_STEPS):
        if i + 4 > n:
            break
        if buf[i] != 0xFF:
            raise MessageError("corrupt_jpeg", f"no JPEG marker at byte {i} before the frame header")
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, RSTn: no length field
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            raise MessageError("corrupt_jpeg", "JPEG image data begins before any frame header")
        seg = (buf[i + 2] << 8) | buf[i + 3]
        if seg < 2:
            raise MessageError("corrupt_jpeg", f"JPEG segment of length {seg} at byte {i}")
        if marker in _SOF_MARKERS:
            if seg < 8 or i + 9 > n:
                raise MessageError("corrupt_jpeg", "truncated JPEG frame header")
            h = (buf[i + 5] << 8) | buf[i + 6]
            w = (buf[i + 7] << 8) | buf[i + 8]
            return w, h
        i += 2 + seg
    raise MessageError("corrupt_jpeg", "no JPEG frame header found")


def png_size(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(width, height) from a PNG's ``IHDR`` chunk, without decoding; raises :class:`MessageError`."""
    buf = bytes(data[:24])
    if buf[:8] != PNG_SIGNATURE:
        raise MessageError("not_png", f"payload of {len(data)} bytes does not start with the PNG signature")
    if len(buf) < 24 or buf[12:16] != b"IHDR":
        raise MessageError("corrupt_png", "PNG without an IHDR chunk first")
    return int.from_bytes(buf[16:20], "big"), int.from_bytes(buf[20:24], "big")


def check_size(w: int, h: int, what: str, max_pixels: int = MAX_PIXELS) -> None:
    """Refuse an image of ``w`` x ``h`` pixels (its own header's word) before it is decoded."""
    if w <= 0 or h <= 0:
        raise MessageError("corrupt_image", f"{what} claims {w}x{h} pixels")
    if w > MAX_SIDE or h > MAX_SIDE or w * h > max_pixels:
        raise MessageError("too_large", f"{what} of {w}x{h} pixels is over the limit ({max_pixels} pixels)")


#: The camera stream's JPEG quality (the edge's and the simulator's default); the views made the
#: pilot's way (evaluation, training, DAgger, the depth network's data) go through the same.
STREAM_JPEG_QUALITY = 85


def jpeg_quality_problem(quality: int) -> str | None:
    """Why ``quality`` is no JPEG quality (OpenCV would clamp it silently), else None."""
    return None if 1 <= quality <= 100 else f"{quality} is not a JPEG quality (1..100)"


def encode_jpeg(rgb: np.ndarray, quality: int = STREAM_JPEG_QUALITY) -> bytes:
    """JPEG bytes of an RGB uint8 image (H, W, 3)."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_jpeg(data: bytes | bytearray | memoryview, header: CameraHeader | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3) from JPEG bytes; raises :class:`MessageError` on anything else.

    A grayscale JPEG is expanded to three channels (a camera may send one). Refused before
    decoding: a payload too large or not a JPEG, a frame header claiming too many pixels, or one
    that disagrees with the camera header.
    """
    n = len(data)
    if n == 0:
        raise MessageError("empty_frame", "empty camera payload")
    if n > MAX_JPEG_BYTES:
        raise MessageError("too_large", f"camera payload of {n} bytes is over {MAX_JPEG_BYTES}")
    w, h = jpeg_size(data)
    check_size(w, h, "JPEG")
    if header is not None and (header.width, header.height) != (w, h):
        raise MessageError(
            "wrong_size", f"frame is {w}x{h} but its header says {header.width}x{header.height}"
        )
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise MessageError("corrupt_jpeg", f"camera payload of {n} bytes: {e}") from None
    if img is None:
        raise MessageError("corrupt_jpeg", f"camera payload of {n} bytes is not a decodable image")
    if img.shape[:2] != (h, w):
        raise MessageError("corrupt_jpeg", f"decoded {img.shape[1]}x{img.shape[0]}, header said {w}x{h}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def decode_png(data: bytes | bytearray | memoryview, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """The image in PNG bytes as stored (e.g. the ``depth`` key's 128x128 uint8 view; colour as
    BGR, as OpenCV reads it); raises :class:`MessageError`, its ``IHDR`` size checked first."""
    n = len(data)
    if n > PAYLOAD_LIMITS["depth"]:
        raise MessageError("too_large", f"PNG payload of {n} bytes is over {PAYLOAD_LIMITS['depth']}")
    w, h = png_size(data)
    check_size(w, h, "PNG", max_pixels)
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise MessageError("corrupt_png", f"PNG payload of {n} bytes: {e}") from None
    if img is None or img.shape[:2] != (h, w):
        raise MessageError("corrupt_png", f"PNG payload of {n} bytes is not a decodable {w}x{h} image")
    return img
